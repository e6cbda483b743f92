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


@pytest.mark.parametrize(
    "api_name,preset,variant",
    [
        ("hirt_jax.models", "tiny", "hirt"),
        ("hirt_jax.models", "tiny", "rt1"),
        ("hirt_jax.models.state_policy", "mlp", "state"),
        ("toy", "toy", "hirt"),
    ],
)
def test_training_drops_the_pad_columns_no_latent_depends_on(api_name, preset, variant):
    """Training keeps tokens up to the longest instruction of the demos; every Models API's
    latent is the same with the trailing pads as without them."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from hirt_jax import data as D
    from hirt_jax import train_config as TC
    from hirt_jax import train_lib as TL

    api = TC.model_api(api_name)
    mcfg, _ = TC.make_configs(api, preset, variant, [], steps=1)
    demos = D.synthetic_demos()
    longest = max(len(str(s).encode()) + 2 for s in demos.ep_instruction)
    tokens = TL.tokenize_episodes(api, mcfg, demos)
    assert longest < mcfg.max_text_len and tokens.shape == (len(demos.ep_instruction), longest)
    full = np.asarray(api.tokenize([str(s) for s in demos.ep_instruction], mcfg.max_text_len))
    np.testing.assert_array_equal(full[:, :longest], tokens)
    assert not full[:, longest:].any()
    params = api.init_params(mcfg, jax.random.PRNGKey(0))
    size = getattr(getattr(mcfg, "vit", None), "image_size", 16)
    image = jnp.asarray(np.random.RandomState(0).randint(0, 256, (len(tokens), size, size, 3)), jnp.uint8)
    np.testing.assert_allclose(
        api.vlm_latent(mcfg, params, image, jnp.asarray(tokens)),
        api.vlm_latent(mcfg, params, image, jnp.asarray(full)),
        atol=1e-5,
    )
