"""Training throughput (samples/s) of the two data paths, on synthetic demos.

  device: the dataset lives on the device; windows are gathered inside the jitted step
  host:   numpy gather on the host in a prefetch thread, batches put on the device(s)
For each path: the data path alone (sampling + gather, no model) and the full train step,
with the step's model FLOPs and the model FLOP utilisation (MFU) against the card's dense
bfloat16 peak (known cards, or --peak-tflops). Prints one JSON object and a table.

The FLOPs are XLA's cost analysis of the step as lowered for the CPU (on a GPU, in a
subprocess with JAX_PLATFORMS=cpu, `--flops-only`). The GPU plugin analyses only compiled
programs, and its count there is far from the model's: the base preset's bf16 step at batch
128 compiled for an H100 (with --xla_gpu_enable_triton_gemm=false) counts 205 GFLOP, the
same step lowered for the CPU 18,276.

  python bench/train_throughput.py                       # tiny HiRT, batch 16, 64 px
  python bench/train_throughput.py --model toy --steps 50
  python bench/train_throughput.py --preset base --set compute_dtype=bfloat16 --batch-size 64
  python bench/train_throughput.py --no-model-options   # the step as the process's XLA flags compile it
  python bench/train_throughput.py --preset base --weights random   # no init program (timing only)
  python bench/train_throughput.py --preset base --batch-size 128 --flops-only   # the step's FLOPs alone
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs_mjx import runtime  # noqa: E402

runtime.setup()  # before jax: XLA flags, third-party noise filters
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from hirt_jax import data as D  # noqa: E402
from hirt_jax import models as M  # noqa: E402
from hirt_jax import train_config as TC  # noqa: E402
from hirt_jax import train_lib as TL  # noqa: E402
from hirt_jax.cli import add_set_argument  # noqa: E402
from hirt_jax.models.summary import program_flops  # noqa: E402

# Dense bfloat16 tensor-core peaks (TFLOP/s) by device kind, from the vendors' data sheets.
BF16_PEAK_TFLOPS = (("H100 PCIe", 756.0), ("H100", 989.4), ("H200", 989.4), ("A100", 312.0))


def bf16_peak_tflops(device_kind: str) -> float | None:
    """The card's dense bfloat16 peak in TFLOP/s, or None for a device not in the table."""
    return next((v for k, v in BF16_PEAK_TFLOPS if k in device_kind), None)


def _time(fn, n: int, warmup: int = 2) -> float:
    for i in range(warmup):
        jax.block_until_ready(fn(i))
    t0 = time.perf_counter()
    out = None
    for i in range(n):
        out = fn(warmup + i)
    jax.block_until_ready(out)
    return time.perf_counter() - t0


def step_flops(model: str, preset: str, variant: str, batch: int, image_size: int, sets=()) -> float | None:
    """Model FLOPs of one train step at this batch: XLA's cost analysis of the step lowered
    (not compiled) on this process's backend, which must be the CPU. The weights are
    host-filled for hirt_jax.models presets (no init program); the count does not depend on
    the dataset, so two short synthetic episodes serve."""
    if jax.default_backend() != "cpu":
        raise RuntimeError("step_flops lowers for the CPU; run it with JAX_PLATFORMS=cpu (see cpu_step_flops)")
    api = TC.model_api(model)
    mcfg, tcfg = TC.make_configs(
        api, preset, variant, list(sets), steps=10_000, batch_size=batch, val_fraction=0.0, data_on_device="device"
    )
    s = TL.build(api, mcfg, tcfg, D.synthetic_demos(2, 20, image_size))
    state = TL.init_state(s, M.random_params(s.mcfg) if model == "hirt_jax.models" else None)
    s = TL.with_vlm_cache(s, state["params"])
    return program_flops(s.step_jit.lower(state, s.arrays_dev, jnp.int32(0), s.stats_dev))


def cpu_step_flops(model: str, preset: str, variant: str, batch: int, image_size: int, sets=(), log=print):
    """Start `step_flops` in a subprocess on the CPU (JAX_PLATFORMS=cpu), for a process on
    another backend, and return a function that waits for it: -> FLOPs, or None (logged) if
    it failed. It runs on the host's CPUs while the caller compiles and times on its device."""
    cmd = [sys.executable, os.path.abspath(__file__), "--flops-only", "--model", model, "--preset", preset]
    cmd += ["--variant", variant, "--batch-size", str(batch), "--image-size", str(image_size)]
    cmd += [f"--set={kv}" for kv in sets]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result() -> float | None:
        out, err = proc.communicate()
        try:
            return json.loads(out.strip().splitlines()[-1])["step_flops"]
        except (IndexError, KeyError, ValueError):
            log(f"the step's FLOPs on the CPU failed (rc {proc.returncode}): {err.strip().splitlines()[-1:]}")
            return None

    return result


def bench(
    model: str,
    preset: str,
    variant: str,
    batch: int,
    steps: int,
    image_size: int,
    episodes: int,
    length: int,
    sets=(),
    paths=("device", "host"),
    peak_tflops: float | None = None,
    model_options: bool = True,
    weights: str = "init",
    log=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True),
) -> dict:
    """The measurements of one model and batch as a JSON-ready dict; `log` gets a line per
    phase (build, data path, compile, timed steps) as it ends, so a capped run shows where
    its time went. weights="random" fills the weights on the host (`hirt_jax.models.random_params`,
    the same tree; speed does not depend on the values) instead of compiling and running the
    model's init program, which for the base preset takes minutes."""
    t_start = time.perf_counter()
    el = lambda: f"{time.perf_counter() - t_start:.0f} s"  # noqa: E731
    api = TC.model_api(model)
    demos = D.synthetic_demos(episodes, length, image_size)
    res = {
        "model": model if model == "toy" else f"{preset}/{variant}",
        "batch_size": batch,
        "image_size": image_size,
        "steps_timed": steps,
        "n_steps_data": int(len(demos.action)),
        "devices": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
        "platform": jax.devices()[0].platform,
    }
    res["sets"] = list(sets)
    res["model_compiler_options"] = TL.model_compiler_options() if model_options else None
    peak = peak_tflops or bf16_peak_tflops(jax.devices()[0].device_kind)
    res["peak_tflops_bf16"] = peak
    # Counted once, on the CPU (the GPU plugin's analysis of the compiled step is far short).
    on_cpu = res["platform"] == "cpu"
    pending_flops = None if on_cpu else cpu_step_flops(model, preset, variant, batch, image_size, sets, log=log)
    res["flops_from"] = "XLA cost analysis of the step lowered for the CPU"
    flops, timed = None, {}
    for path in paths:
        mcfg, tcfg = TC.make_configs(
            api, preset, variant, list(sets), steps=10_000, batch_size=batch, val_fraction=0.0, data_on_device=path
        )
        s = TL.build(api, mcfg, tcfg, demos)
        t0 = time.perf_counter()
        state = TL.init_state(s, None if weights == "init" else M.random_params(s.mcfg))
        jax.block_until_ready(state)
        res["init_s"] = round(time.perf_counter() - t0, 1)
        log(f"{path}: weights ({weights}) ready in {res['init_s']} s, at {el()}")
        s = TL.with_vlm_cache(s, state["params"])  # --set vlm_cache=true: the VLM's features per frame
        res["data_mb"] = round(s.data_bytes / 2**20, 1)
        log(f"{path}: built ({res['data_mb']} MB of data) at {el()}")
        T, asyn = int(mcfg.context_len), bool(mcfg.async_sampling)
        # data path alone
        if path == "device":
            gather = jax.jit(
                lambda d, st: D.gather(
                    d,
                    D.sample_indices(
                        D.step_key(s.key, st, 0), d["targets"], d["ep_start"], d["step_ep"], batch, T, asyn
                    ),
                )
            )
            dt = _time(lambda i: gather(s.arrays_dev, jnp.int32(i)), steps)
        else:
            loader = TL.host_loader(s, 0)
            try:
                dt = _time(lambda i: next(loader)[1], steps)
            finally:
                loader.close()
        res[f"{path}_data_samples_per_s"] = round(steps * batch / dt, 1)
        log(f"{path}: data path timed at {el()}")
        # full train step
        # One ahead-of-time compile serves the cost analysis and the timed steps.
        data = s.arrays_dev if path == "device" else _first_batch(s)
        t0 = time.perf_counter()
        lowered = s.step_jit.lower(state, data, jnp.int32(0), s.stats_dev)  # the training's program and options
        compiled = lowered.compile(compiler_options=TL.model_compiler_options() if model_options else None)
        step_fn = lambda st, d, i: compiled(st, d, i, s.stats_dev)  # noqa: E731
        res[f"{path}_compile_s"] = round(time.perf_counter() - t0, 1)
        log(f"{path}: train step compiled in {res[f'{path}_compile_s']} s, at {el()}")
        if on_cpu:
            flops = program_flops(lowered)
        if path == "device":

            def one(i):
                nonlocal state
                state, m = step_fn(state, s.arrays_dev, jnp.int32(i))
                return m["loss"]

            dt = _time(one, steps)
        else:
            loader = TL.host_loader(s, 0)

            def one(i):
                nonlocal state
                _, b = next(loader)
                state, m = step_fn(state, b, jnp.int32(i))
                return m["loss"]

            try:
                dt = _time(one, steps)
            finally:
                loader.close()
        res[f"{path}_train_samples_per_s"] = round(steps * batch / dt, 1)
        log(f"{path}: {steps} train steps timed at {el()}")
        res[f"{path}_train_step_ms"] = round(1000 * dt / steps, 2)
        timed[path] = dt
    if pending_flops is not None:
        flops = pending_flops()
        log(f"the step's FLOPs, counted on the CPU, in at {el()}")
    for path, dt in timed.items():
        res[f"{path}_step_gflop"] = None if flops is None else round(flops / 1e9, 3)
        tflops_s = None if flops is None else flops * steps / dt / 1e12
        res[f"{path}_tflops_per_s"] = None if tflops_s is None else round(tflops_s, 3)
        res[f"{path}_mfu"] = None if tflops_s is None or not peak else round(tflops_s / peak, 4)
    return res


def _first_batch(s):
    loader = TL.host_loader(s, 0)
    try:
        return next(loader)[1]
    finally:
        loader.close()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="hirt_jax.models", help="hirt_jax.models or toy")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--variant", default="hirt")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--length", type=int, default=50)
    add_set_argument(p, help="config override as in train.py (repeatable)")
    p.add_argument("--paths", nargs="+", choices=("device", "host"), default=["device", "host"])
    p.add_argument(
        "--peak-tflops", type=float, default=None, help="the device's peak TFLOP/s for MFU (default: known GPUs)"
    )
    p.add_argument(
        "--no-model-options",
        action="store_true",
        help="compile the train step without train_lib.model_compiler_options (the process's XLA flags alone)",
    )
    p.add_argument(
        "--weights",
        choices=("init", "random"),
        default="init",
        help="init: the model's init program; random: host-filled weights of the same tree, no init "
        "program (timing only; hirt_jax.models presets)",
    )
    p.add_argument(
        "--flops-only",
        action="store_true",
        help="print the train step's FLOPs (JSON {\"step_flops\": ...}) and stop; lowers for the CPU, no timing",
    )
    a = p.parse_args(argv)
    if a.flops_only:
        if jax.default_backend() != "cpu":
            p.error("--flops-only counts the step as lowered for the CPU: run it with JAX_PLATFORMS=cpu")
        print(json.dumps({"step_flops": step_flops(a.model, a.preset, a.variant, a.batch_size, a.image_size, a.sets)}))
        return
    if a.weights == "random" and a.model != "hirt_jax.models":
        p.error(f"--weights random needs --model hirt_jax.models (random_params), not {a.model}")
    r = bench(
        a.model,
        a.preset,
        a.variant,
        a.batch_size,
        a.steps,
        a.image_size,
        a.episodes,
        a.length,
        a.sets,
        tuple(a.paths),
        a.peak_tflops,
        not a.no_model_options,
        a.weights,
    )
    print(json.dumps(r))
    hdr = f"{'data only (samples/s)':>22} {'train step (samples/s)':>23} {'step ms':>9} {'GFLOP/step':>11} {'MFU':>7}"
    print(f"\n{'path':8} {hdr}")
    for path in a.paths:
        gf, mfu = r[path + "_step_gflop"], r[path + "_mfu"]
        print(
            f"{path:8} {r[path + '_data_samples_per_s']:>22.1f} {r[path + '_train_samples_per_s']:>23.1f} "
            f"{r[path + '_train_step_ms']:>9.2f} {'-' if gf is None else f'{gf:.2f}':>11} "
            f"{'-' if mfu is None else f'{100 * mfu:.1f}%':>7}"
        )
    print(f"({r['model']}, batch {r['batch_size']}, {r['image_size']} px, {r['devices']})")


if __name__ == "__main__":
    main()
