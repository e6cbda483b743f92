"""No instruction of the task suite loses a word to the model's text length."""

import itertools

import pytest

from envs_mjx.tasks import COLOUR_NAMES, FAMILIES
from envs_mjx.tasks.base import INSTRUCTION_SETS
from hirt_jax import text
from hirt_jax.models import get_config


def all_instructions():
    """Every template of every instruction set of every family, filled with every colour word
    in every slot."""
    out = set()
    for fam in FAMILIES.values():
        for t in itertools.chain.from_iterable(fam().templates(w) for w in INSTRUCTION_SETS):
            slots = sorted({f"c{i}" for i in range(4) if f"{{c{i}}}" in t})
            for words in itertools.product(COLOUR_NAMES, repeat=len(slots)):
                out.add(t.format(**dict(zip(slots, words))))
    return sorted(out)


@pytest.mark.parametrize("preset", ["tiny", "base"])
def test_every_instruction_survives_tokenization_whole(preset):
    cfg = get_config(preset, "hirt")
    texts = all_instructions()
    assert len(texts) > 300 and any("yellow" in t for t in texts)
    tokens = text.tokenize(texts, cfg.max_text_len)
    assert text.detokenize(tokens) == texts


def test_too_long_instruction_is_refused_by_training():
    from hirt_jax import data as D
    from hirt_jax import train_config as TC
    from hirt_jax import train_lib as TL

    api = TC.model_api("toy")
    mcfg, _ = TC.make_configs(api, "toy", "hirt", ["max_text_len=12"], steps=1)
    with pytest.raises(TC.TrainError, match=r"needs \d+ tokens .*max_text_len"):
        TL.tokenize_episodes(api, mcfg, D.synthetic_demos())
