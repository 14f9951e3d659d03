"""Reading openpi's reference outputs (`tests/fixtures/`) into this project's objects."""

import json
import pathlib

import flax
import numpy as np

from stmerge_jax.flops import ViTSize
from stmerge_jax.models import pi05

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"


def pi05_small(folder: pathlib.Path = FIXTURES):
    """openpi's small Pi0(pi05=True): (the npz's arrays, the matching Pi05Config, its params, its Observation)."""
    data = np.load(folder / "openpi_pi05_small.npz")
    meta = json.loads((folder / "openpi_pi05_small.json").read_text())["config"]
    params = flax.traverse_util.unflatten_dict(
        {tuple(k.split("/")[1:]): data[k] for k in data.files if k.startswith("params/")})
    v = meta["siglip"]
    config = pi05.Pi05Config(
        vision=ViTSize(v["width"], v["depth"], v["mlp_dim"], v["num_heads"], tuple(v["patch_size"])),
        paligemma_variant=meta["paligemma_variant"], action_expert_variant=meta["action_expert_variant"],
        action_dim=meta["action_dim"], action_horizon=meta["action_horizon"], max_token_len=meta["max_token_len"],
        dtype=meta["dtype"], vocab_size=meta["vocab_size"])
    obs = pi05.Observation(
        images={k: data[f"obs/images/{k}"] for k in pi05.IMAGE_KEYS},
        image_masks={k: data[f"obs/image_masks/{k}"] for k in pi05.IMAGE_KEYS},
        state=data["obs/state"], tokenized_prompt=data["obs/tokenized_prompt"],
        tokenized_prompt_mask=data["obs/tokenized_prompt_mask"])
    return data, config, params, obs
