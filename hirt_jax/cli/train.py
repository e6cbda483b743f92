"""Train a HiRT policy on recorded demos, following a named recipe (`hirt_jax.recipes`).

`python train.py` with no arguments is the README's main job on a 2-core CPU, the `cpu`
recipe: it records the recipe's demos into ./demos/cpu if they are missing, trains HiRT tiny,
saves checkpoints to ./runs/cpu-hirt and evaluates it (and a do-nothing baseline) at the end.
`--recipe gpu` is the GPU run, `--recipe state` the privileged-state ceiling.

Examples:
  python train.py --recipe gpu
  python train.py --steps 500 --set lr_policy=1e-3 --set policy.context_len=3
  python train.py --out runs/x --resume          # continue a killed run exactly
Flags left out take the recipe's values. Config overrides (--set key=value, repeatable,
applied after the recipe's): a TrainConfig field (steps, batch_size, lr_policy, lr_vlm,
warmup_steps, weight_decay, clip_norm, grad_accum, val_fraction, val_every, log_every,
keep_last, aug_shift, aug_jitter, vlm_cache, data_on_device, image_size, ...) or a model config field
(latent_dim=32, compute_dtype=bfloat16, policy.context_len=3, lora.rank=8, ...). Values are
parsed as JSON where possible. The recipe's model overrides apply only to its own model
(--preset / --model-api left out or equal to the recipe's).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from envs_mjx import runtime

runtime.setup()  # before jax: XLA flags, third-party noise filters
from hirt_jax import recipes as RC
from hirt_jax.cli import add_set_argument

T_START = time.perf_counter()


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="train.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--recipe",
        default="cpu",
        help=f"training recipe: {', '.join(RC.RECIPES)} (default cpu, the 2-core CPU main job)",
    )
    p.add_argument("--preset", default=None, help="model preset: tiny | base | instructblip-7b (default: the recipe's)")
    p.add_argument(
        "--variant", default=None, help="hirt | hirt-ic | hirt-cd | hirt-as | vanilla-vla | rt1 (default: the recipe's)"
    )
    p.add_argument("--data", default=None, help="demo directory (default demos/<recipe>, recorded there if missing)")
    p.add_argument(
        "--tasks",
        default=None,
        help="'all' or comma-separated tasks to record when the default data is missing (default: the recipe's; "
        "other tasks than the recipe's go to demos/<recipe>-all or demos/<recipe>-<tasks>)",
    )
    p.add_argument(
        "--episodes",
        default=None,
        help="episodes per task to record when the default data is missing: N, or N,FAMILY=M,... "
        "(default: the recipe's)",
    )
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="global batch size, a multiple of the device count (default: the recipe's)",
    )
    p.add_argument("--out", default=None, help="run directory (default runs/<recipe>-<variant>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--seed", type=int, default=0, help="seed of init, sampling and augmentation (default 0)")
    p.add_argument(
        "--vlm-weights",
        default=None,
        help="pretrained VLM: a HF InstructBLIP checkpoint dir or one converted with "
        "`python -m hirt_jax.weights`; its config sets the VLM dimensions, LoRA on top",
    )
    add_set_argument(p)
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=None,
        help="episodes per task of the final evaluation (0 = skip; default: the recipe's)",
    )
    p.add_argument(
        "--eval-intervals",
        default=None,
        help="comma-separated VLM refresh intervals of the final evaluation (default: the recipe's)",
    )
    p.add_argument("--no-baseline", action="store_true", help="skip the do-nothing baseline of the final evaluation")
    p.add_argument(
        "--no-progress", action="store_true", help="no progress (a bar on a terminal, a line every 30 s otherwise)"
    )
    from envs_mjx.console import add_verbosity_args

    add_verbosity_args(p)  # -q / -v
    p.add_argument(
        "--model-api",
        default=None,
        help="Models API: hirt_jax.models, hirt_jax.models.state_policy or 'toy' (a tiny "
        "stand-in for pipeline tests); default: the recipe's",
    )
    return with_recipe(p.parse_args(argv))


def _fail(msg: str):
    raise SystemExit(f"train.py: error: {msg}")


def with_recipe(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the flags left out from the recipe; `args.recipe_sets` holds the recipe's
    overrides that apply (its model overrides only for its own model API and preset)."""
    try:
        r = RC.get_recipe(args.recipe)
    except ValueError as e:
        _fail(f"--recipe: {e}")
    own_model = args.model_api in (None, r.model_api) and args.preset in (None, r.preset)
    for flag, value in (
        ("model_api", r.model_api),
        ("preset", r.preset),
        ("variant", r.variant),
        ("tasks", ",".join(r.tasks)),
        ("episodes", r.episodes_per_task),
        ("steps", r.steps),
        ("batch_size", r.batch_size),
        ("eval_episodes", r.eval_episodes),
        ("eval_intervals", ",".join(map(str, r.eval_intervals))),
    ):
        if getattr(args, flag) is None:
            setattr(args, flag, value)
    args.recipe_sets = [*(r.model_sets_for(args.variant) if own_model else ()), *r.train_sets]
    args.recipe_obj = r
    return args


def check_args(args) -> tuple[int, ...]:
    """Refuse bad flags before any work starts (nothing is read, built or written yet).
    Returns the VLM intervals of the final evaluation (() when it is skipped)."""
    from envs_mjx._paths import dir_problem

    for flag, v in (("--steps", args.steps), ("--batch-size", args.batch_size)):
        if v is not None and v < 1:
            _fail(f"{flag} {v}: want an integer >= 1")
    if args.eval_episodes < 0:
        _fail(f"--eval-episodes {args.eval_episodes}: want an integer >= 1, or 0 to skip the final evaluation")
    args.task_list = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        from envs_mjx.tasks import FAMILIES, episode_counts, resolve_tasks
    except ImportError:  # no simulator: --data names the demos, the list stays as given
        args.all_tasks = ()
    else:
        try:
            args.task_list = resolve_tasks(args.tasks)
        except ValueError as e:
            _fail(f"--tasks: {e}")
        try:
            episode_counts(args.task_list, args.episodes, "--episodes")
        except ValueError as e:
            _fail(str(e))
        args.all_tasks = tuple(sorted(FAMILIES))
    out = args.out or os.path.join("runs", f"{args.recipe}-{args.variant}")
    if problem := dir_problem(out):
        _fail(f"--out {out}: {problem}")
    if args.eval_episodes == 0:
        return ()
    try:
        from hirt_jax import evaluate
    except ImportError as e:
        _fail(f"hirt_jax.evaluate is unavailable ({e}); pass --eval-episodes 0 to skip the final evaluation")
    try:
        intervals = [int(k) for k in args.eval_intervals.split(",") if k.strip()]
    except ValueError:
        _fail(f"--eval-intervals {args.eval_intervals!r}: want comma-separated integers >= 1, e.g. 1,4")
    try:
        return evaluate.check_args(intervals=intervals, episodes=args.eval_episodes)
    except evaluate.EvalError as e:
        _fail(f"final evaluation (--eval-intervals / --eval-episodes): {e}")


def _counts_words(x) -> str:
    """A meta.json "episodes_per_task" (an int, or {task: n}) as words."""
    return ", ".join(f"{t} {n}" for t, n in x.items()) if isinstance(x, dict) else str(x)


def recipe_demos_mismatch(meta: dict, recipe: RC.Recipe, tasks: list[str], episodes: int | str) -> str | None:
    """What differs between a demos dir's meta.json and the demos the recipe records (tasks,
    episodes per task, image size, DART noise, front view), as words, or None."""
    if "tasks" not in meta and "episodes_per_task" not in meta:  # a meta from before these fields
        return None
    have_tasks = sorted(meta.get("tasks") or [])
    noise = float(meta.get("action_noise", 0.0))  # absent when 0
    if have_tasks != sorted(tasks):
        return f"demos of {', '.join(have_tasks) or 'no tasks'}, not of {', '.join(tasks)}"
    from envs_mjx.tasks import episode_counts, episodes_meta

    want = episodes_meta(episode_counts(tasks, episodes))
    if meta.get("episodes_per_task") != want:
        have = _counts_words(meta.get("episodes_per_task"))
        return f"{have} demos per task, not the {recipe.name} recipe's {_counts_words(want)}"
    if meta.get("image_size") != recipe.image_size:
        return f"{meta.get('image_size')} px demos, not the {recipe.name} recipe's {recipe.image_size} px"
    if noise != recipe.action_noise:
        return f"demos with action noise {noise}, not the {recipe.name} recipe's {recipe.action_noise}"
    view = (meta.get("env_config") or {}).get("front_view", "scene")  # absent at the default
    if view != recipe.front_view:
        return f"demos of the {view!r} front view, not the {recipe.name} recipe's {recipe.front_view!r}"
    return None


def ensure_demos(
    path: str,
    default: bool,
    recipe: RC.Recipe,
    tasks: list[str],
    episodes: int | str,
    log=print,
    progress: bool = True,
) -> None:
    """Record the recipe's demos (at its image size and DART noise) when they are missing;
    only for the default data dir."""
    if not default:
        return
    mpath = os.path.join(path, "meta.json")
    if os.path.exists(mpath):
        try:
            with open(mpath) as f:
                meta = json.load(f)
        except (OSError, ValueError):
            meta = {"complete": False}
        problem = recipe_demos_mismatch(meta, recipe, tasks, episodes)
        if problem:
            _fail(
                f"{path} holds {problem}; move it aside so that the recipe records its own demos, "
                f"or pass --data {path} to train on these"
            )
        if meta.get("complete", True):
            return
        log(f"{path}: recording incomplete; resuming it", flush=True)
    try:
        from envs_mjx import dataset, recording
        from envs_mjx.env import EnvConfig
        from envs_mjx.tasks import episode_counts
    except ImportError as e:
        _fail(f"demos {path!r} are missing and envs_mjx.recording is unavailable ({e})")
    counts = episode_counts(tasks, episodes)
    log(
        f"recording the {recipe.name} recipe's demos into {path} (episodes: {_counts_words(counts)}; "
        f"{recipe.image_size} px) ...",
        flush=True,
    )
    t0 = time.perf_counter()
    cfg = EnvConfig(image_size=recipe.image_size, front_view=recipe.front_view)
    try:
        recording.record(
            tasks,
            episodes,
            "seen",
            path,
            batch=min(recipe.record_batch, max(counts.values())),
            cfg=cfg,
            progress=progress,
            log=log,
            action_noise=recipe.action_noise,
        )
    except (ValueError, dataset.DatasetError) as e:
        _fail(f"recording the default demos failed: {str(e).splitlines()[0]}")
    log(f"recorded in {time.perf_counter() - t0:.0f} s", flush=True)


def load_demos(path: str):
    try:
        from envs_mjx import dataset
    except ImportError as e:
        _fail(f"cannot import envs_mjx.dataset ({e})")
    try:
        return dataset.load(path)
    except dataset.DatasetError as e:
        _fail(str(e))


class EvalFailed(RuntimeError):
    """The final evaluation failed after training (message is one line)."""


def run_eval(run_dir: str, episodes: int, intervals=(1,), baseline: bool = True, log=print):
    """Short closed-loop evaluation of the run's best checkpoint on its training tasks, on
    evaluation seeds (disjoint from the demo seeds), and of the do-nothing baseline on the
    same episodes. Writes run_dir/eval/results.{json,csv} and main_job.json (the comparison)."""
    from hirt_jax import evaluate  # importable: checked by check_args

    out = os.path.join(run_dir, "eval")
    t0 = time.perf_counter()
    try:
        # One compiled rollout per task serves every interval and the do-nothing baseline
        # (schedule arrays and the zero-action flag are traced arguments).
        records = evaluate.evaluate(
            run_dir,
            intervals=intervals,
            episodes=episodes,
            out_dir=out,
            speed_calls=20,
            with_baseline=baseline,
            log=log,
        )
        t_pol = time.perf_counter() - t0 - sum(r["wall_s"] for r in records if r["variant"] == "do-nothing")
        evaluate.write_outputs(records, out, plot=False)
    except Exception as e:  # noqa: BLE001  (training results are saved; main reports and exits != 0)
        raise EvalFailed(
            f"final evaluation failed ({e.__class__.__name__}: "
            f"{str(e).splitlines()[0] if str(e) else ''}); the checkpoints in {run_dir} "
            f"are kept: evaluate them with `python eval.py --ckpt {run_dir}`"
        ) from e
    print(evaluate.format_table(records))
    avg = evaluate.average_records(records)
    cmp_ = {
        "policy": {f"k={r['interval']}": round(r["rate"], 3) for r in avg if r["variant"] != "do-nothing"},
        "do_nothing": next((round(r["rate"], 3) for r in avg if r["variant"] == "do-nothing"), None),
        "episodes_per_task": episodes,
        "tasks": sorted({r["task"] for r in records}),
        "eval_seed_first": records[0]["seed_first"] if records else None,
        "eval_policy_s": round(t_pol, 1),
        "eval_total_s": round(time.perf_counter() - t0, 1),
    }
    with open(os.path.join(out, "main_job.json"), "w") as f:
        json.dump(cmp_, f, indent=1)
    print(
        "success (average over tasks): policy "
        + ", ".join(f"{k} {v:.2f}" for k, v in cmp_["policy"].items())
        + (f" | do-nothing {cmp_['do_nothing']:.2f}" if cmp_["do_nothing"] is not None else "")
    )
    return {"records": records, "comparison": cmp_}


def configs_from_args(args: argparse.Namespace):
    """(model API, model config, TrainConfig) of parsed `train.py` arguments: the recipe's
    overrides, a pretrained VLM's config (--vlm-weights), then --set. Exits with a one-line
    error on a bad setting."""
    from hirt_jax import train_config as TC

    vlm_sets = []
    if args.vlm_weights is not None:
        from hirt_jax.weights import instructblip as W

        try:
            overrides, _ = W.read_vlm_config(args.vlm_weights)
        except (OSError, ValueError, W.WeightConversionError) as e:
            _fail(f"--vlm-weights {args.vlm_weights}: {str(e).splitlines()[0]}")
        vlm_sets = [f"{k}={json.dumps(v)}" for k, v in overrides.items()] + [f"vlm_weights={args.vlm_weights}"]
    kw = {"seed": args.seed, "steps": args.steps, "batch_size": args.batch_size}
    try:
        api = TC.model_api(args.model_api)
    except TC.TrainError as e:
        _fail(f"--model-api: {e}")
    except ImportError as e:
        _fail(f"cannot import hirt_jax.models ({e})")
    try:
        mcfg, tcfg = TC.make_configs(api, args.preset, args.variant, [*args.recipe_sets, *vlm_sets, *args.sets], **kw)
    except TC.TrainError as e:
        _fail(str(e))
    return api, mcfg, tcfg


def main(argv=None) -> int:
    """`train.py` / `hirt-train`: train, evaluate and print the summary; exit status 0."""
    run(argv)
    return 0


def run(argv=None) -> dict:
    """Everything `main` does; returns the summary it prints (main_job_summary.json)."""
    args = parse_args(argv)
    intervals = check_args(args)
    from envs_mjx.console import apply_verbosity

    say = apply_verbosity(args)  # print, or nothing under --quiet
    runtime.enable_compilation_cache()  # HIRT_JAX_CACHE_DIR=off disables it
    from hirt_jax import checkpoint as C
    from hirt_jax import data as D
    from hirt_jax import train_config as TC
    from hirt_jax import train_lib as TL

    import jax

    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize()  # reads JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID

    api, mcfg, tcfg = configs_from_args(args)
    if tcfg.batch_size % jax.device_count():
        _fail(f"batch size {tcfg.batch_size} is not divisible by the {jax.device_count()} devices")
    run_dir = args.out or os.path.join("runs", f"{args.recipe}-{args.variant}")
    if (
        not args.resume
        and os.path.isdir(os.path.join(run_dir, "checkpoints"))
        and os.listdir(os.path.join(run_dir, "checkpoints"))
    ):
        _fail(f"{run_dir} already holds checkpoints; pass --resume to continue it or choose another --out")
    tasks = args.task_list
    data = args.data or args.recipe_obj.data_dir_for(tasks, args.all_tasks)
    t_rec = time.perf_counter()
    progress = not (args.no_progress or args.quiet)
    ensure_demos(data, args.data is None, args.recipe_obj, tasks, args.episodes, log=say, progress=progress)
    t_rec = time.perf_counter() - t_rec
    demos = load_demos(data)

    t0 = time.perf_counter()
    try:
        res = TL.train(
            run_dir,
            api,
            mcfg,
            tcfg,
            demos,
            resume=args.resume,
            meta_extra={"data": os.path.abspath(data), "recipe": args.recipe},
            progress=progress,
            log=say,
        )
    except (TC.TrainError, D.DataError, C.CheckpointError) as e:
        _fail(str(e))
    dt = time.perf_counter() - t0
    hist = res["history"]
    summary = {
        "run_dir": run_dir,
        "step": res["step"],
        "first_loss": hist[0][1] if hist else None,
        "final_loss": hist[-1][1] if hist else None,
        "val_loss": res["val_loss"],
        "best_val_loss": res["best_val_loss"],
        "train_s": round(dt, 1),
        "record_s": round(t_rec, 1),
        **{k: round(v, 2) for k, v in res.get("timing", {}).items()},
        "data_on_device": res["setup"].on_device,
    }
    print(json.dumps(summary))
    eval_error = None
    if args.eval_episodes > 0:
        try:
            ev = run_eval(run_dir, args.eval_episodes, intervals, baseline=not args.no_baseline, log=say)
        except EvalFailed as e:
            ev, eval_error = None, str(e)
        summary["eval"] = ev["comparison"] if ev else None
    summary["total_s"] = round(time.perf_counter() - T_START, 1)
    with open(os.path.join(run_dir, "main_job_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(
        json.dumps(
            {k: summary[k] for k in ("record_s", "init_s", "first_step_s", "train_s", "total_s") if k in summary}
        )
    )
    if eval_error:
        _fail(eval_error)
    return summary


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
