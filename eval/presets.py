"""Presets the commands and tests name: model sizes, prompt lengths, resolution ladders, merge layers, replanning.

Model sizes (`MODELS`): "cpu" is the size trained here; "paper" is openpi's pi0.5 (So400m/14, gemma_2b,
gemma_300m), whose resolution ladder `LADDERS["paper"]` (224 / 512 / 1024 px: 256 / 1296 / 5329
tokens per camera) is the paper's, for a GPU. The CPU ladder keeps the token counts' ratios
(32 / 64 / 128 px with 8-px patches: 16 / 64 / 256 tokens per camera, 1x / 4x / 16x). `VIDEO_SIZES`: the
video QA model's encoder variant, answer decoder, resolution and frames; "smoke" sizes are for CI.
"""

from __future__ import annotations

from stmerge_eval.policy.answer_model import DecoderConfig
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import gemma, pi05
from stmerge_jax.schedule import MergeSchedule, method_schedule

MERGE_LAYERS = (0, 1)  # SigLIP layers that merge (the shallow ones, as the paper)

MODELS = {
    # SigLIP 128 x 4 layers (8-px patches), LM 128 x 4, action expert 64 x 4: about 2.1M parameters
    "cpu": pi05.Pi05Config(
        vision=ViTSize(128, 4, 512, 4, (8, 8)), paligemma_variant=gemma.GemmaConfig(128, 4, 384, 2, 1, 64),
        action_expert_variant=gemma.GemmaConfig(64, 4, 192, 2, 1, 64), action_dim=8, action_horizon=10,
        dtype="float32", query_chunk=None),
    "smoke": pi05.Pi05Config(
        vision=ViTSize(32, 2, 64, 2, (8, 8)), paligemma_variant=gemma.GemmaConfig(32, 2, 64, 2, 1, 16),
        action_expert_variant=gemma.GemmaConfig(16, 2, 32, 2, 1, 16), action_dim=8, action_horizon=10,
        dtype="float32", query_chunk=None),
    "paper": pi05.Pi05Config(action_dim=32, action_horizon=10),  # openpi's pi05_libero
}
PROMPT_TOKENS = {"cpu": 32, "smoke": 32, "paper": 200}
# Resolution ladders (px -> the share of each camera's tokens the merge methods keep there by default): the
# merge ratio grows with the resolution, as in the paper (speed-ups 1.7x / 3.1x / 8.3x at 224 / 512 / 1024).
LADDERS = {"cpu": {32: 0.5, 64: 0.25, 128: 0.1}, "paper": {224: 0.5, 512: 0.25, 1024: 0.1}}
DEFAULT_KEEP = {res: keep for ladder in LADDERS.values() for res, keep in ladder.items()}
# Evaluation seeds: the first of each split's range (`closed_loop.split_seeds`), both far above the
# demonstrations' seeds (0, 1, 2, ...): choose on "validation", report "test" once.
SPLITS = {"validation": 100_000, "test": 200_000}
REPLAN_STEPS = 5  # openpi's LIBERO example executes 5 of the 10 predicted actions, then asks again


def merge_schedule(method: str | None, keep: float | None, config: pi05.Pi05Config,
                   layers=MERGE_LAYERS) -> MergeSchedule:
    """No merging (method None), or a method's reference schedule keeping `keep` of each camera's tokens
    after `layers` of the config's SigLIP (ToMe, which removes at most half a layer, in the layers after them
    as it needs)."""
    if method is None:
        return MergeSchedule()
    if keep is None:
        raise ValueError(f"method {method!r} needs a keep ratio")
    return method_schedule(method, config.grid, keep, layers, depth=config.vision_size.depth)


# The sizes `--smoke` runs a long command at (what CI runs), by command; `apply_smoke` sets them on its arguments.
SMOKE = {
    "vla train": {"steps": 12, "batch_size": 8, "warmup": 2, "checkpoint_every": 6, "log_every": 3},
    "vla evaluate": {"tasks": 1, "episodes": 2, "repeats": 3, "max_steps": 20, "stem": "vla_smoke"},
    "video make": {"size": "smoke", "test_seeds": 1, "clips_per_episode": 2},
    "video train": {"size": "smoke", "steps": 12, "batch_size": 4, "warmup": 2, "checkpoint_every": 6, "log_every": 2},
    "video evaluate": {"repeats": 3, "batch": 4},
    "video sweep": {"grid": "smoke", "clips": 8, "batch": 4},
    "video mechanism": {"clips": 4, "batch": 4},
    "video budgets": {"clips": 4, "batch": 4, "repeats": 3},
    "demos": {"tasks": ["0"], "episodes": 2, "resolution": 64, "batch": 2},
    "bench experts": {"episodes": 2, "batch": 2, "tasks": 1},
    "bench scenes": {"batches": [2], "resolutions": [64], "steps": 3, "tasks": 1},
    "bench serve": {"agent": "base32", "clients": [1, 2], "requests": 3, "max_batch": 2},
    "bench devices": {"model": "smoke", "batch": 4, "steps": 2, "noise_samples": 1, "model_devices": [1, 8]},
    # mu/14 has one layer, and ToMe's split removes at most half of a layer's tokens
    "bench siglip": {"variant": "mu/14", "resolutions": [112, 224], "keeps": [0.75, 0.5], "layers": [0], "repeats": 1},
    "bench pi05": {"stack": "smoke", "resolutions": [112], "keeps": [0.3], "layers": [0], "repeats": 1},
}


def apply_smoke(args, command: str) -> None:
    """Set the smoke sizes of `command` (a key of SMOKE) on parsed arguments."""
    for name, value in SMOKE[command].items():
        setattr(args, name, value)


VIDEO_SIZES = {  # encoder variant, decoder, resolution (px), frames
    "cpu": ("cpu", DecoderConfig(), 112, 16),
    # a decoder with the language model's share of the paper's FLOPs (about 70% of the unmerged call; Qwen2.5-VL-7B:
    # 73%), deep enough for FastV's pruning after its second layer to save compute (issue 29)
    "cpu-llm": ("cpu", DecoderConfig(width=512, depth=8, num_heads=8, mlp_dim=1376), 112, 16),
    "smoke": ("smoke", DecoderConfig(width=32, depth=2, num_heads=2, mlp_dim=64, fourier=4), 32, 8),
}
