"""Instruction sets: the training templates, held-out paraphrases and bare colour words an env
draws its instructions from (EnvConfig.instructions), through recording and evaluation."""

import numpy as np
import pytest

from envs_mjx.env import EnvConfig, make_env
from envs_mjx.tasks import COLOUR_NAMES, FAMILIES, INSTRUCTION_SETS


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_sets_of_every_family(name):
    fam = FAMILIES[name]()
    train, heldout, colour = (fam.templates(w) for w in INSTRUCTION_SETS)
    assert len(heldout) >= 2 and not set(heldout) & set(train)  # paraphrases no demo uses
    ids = np.arange(4)[::-1].copy()  # colour ids 3, 2, 1, 0
    named = {COLOUR_NAMES[c] for c in ids[: fam.n_colour_args]}
    for which in INSTRUCTION_SETS:
        text = fam.instruction({"colour_ids": ids}, np.random.default_rng(0), which)
        assert {w for w in text.split() if w in COLOUR_NAMES} == named, (which, text)
    assert fam.instruction({"colour_ids": ids}, np.random.default_rng(0), "colour") == " ".join(
        COLOUR_NAMES[c] for c in ids[: fam.n_colour_args]
    )
    with pytest.raises(ValueError, match="unknown instruction set 'para'"):
        fam.templates("para")


def test_env_draws_from_its_configured_set():
    info = {"colour_ids": np.array([4, 0, 1])}
    texts = {
        w: make_env("reach", cfg=EnvConfig(render=False, instructions=w)).instruction(info, 3) for w in INSTRUCTION_SETS
    }
    assert texts["colour"] == "purple"
    assert texts["train"] in {t.format(c0="purple") for t in FAMILIES["reach"].instruction_templates}
    assert texts["heldout"] in {t.format(c0="purple") for t in FAMILIES["reach"].heldout_templates}
    with pytest.raises(ValueError, match="EnvConfig.instructions='words' must be one of train, heldout, colour"):
        EnvConfig(instructions="words")


def test_recording_refuses_heldout_paraphrases(tmp_path):
    from envs_mjx.recording import record

    with pytest.raises(ValueError, match="held-out paraphrases"):
        record(["reach"], 1, "seen", str(tmp_path / "d"), cfg=EnvConfig(instructions="heldout"), progress=False)
    assert not (tmp_path / "d").exists()


def _any_env(task, split):
    return make_env("reach", split, EnvConfig(render=False))


def test_evaluation_overrides_the_checkpoints_set():
    from hirt_jax import evaluate as E
    from hirt_jax import harness

    with pytest.raises(E.EvalError, match="unknown instruction set 'words'"):
        E.check_args(instructions="words")
    st = E.EvalSettings.checked(episodes=2, instructions="heldout")
    assert E.EvalSettings.checked(**st.to_json()).instructions == "heldout"
    agent = harness.make_agent(E.zero_policy, name="stub", env_config={"render": False})  # compiles nothing here
    job = E.prepare(st, tasks=["reach"], agent=agent, log=lambda *a: None)
    assert job.envs["reach"].cfg.instructions == "heldout"
    job = E.prepare(E.EvalSettings.checked(episodes=2), tasks=["reach"], agent=agent, log=lambda *a: None)
    assert job.envs["reach"].cfg.instructions == "train"  # the agent's env config (here: the default)
    with pytest.raises(E.EvalError, match="instructions= applies to the default envs"):
        E.prepare(st, tasks=["reach"], agent=agent, env_factory=_any_env, log=lambda *a: None)
