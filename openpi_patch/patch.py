"""Switch ST-Merge on inside openpi: its `Pi0` / pi0.5 and `Pi0FAST` merge once built after `enable`.

openpi's models look up `openpi.models.siglip.Module` when they are constructed, so
replacing that factory with `stmerge_jax.models.siglip.Module` (the same call, the same
parameter tree) plus a schedule makes every model built afterwards merge, in
`sample_actions` and `compute_loss` alike; openpi sizes its prefix masks from the tokens it
gets. Optionally:

- `resolution`: openpi resizes every image to `openpi.models.model.IMAGE_RESOLUTION` (224)
  in `preprocess_observation` and in the `ResizeImages(224, 224)` of its data transforms;
  both follow `resolution` while enabled. The SigLIP parameters keep the 224-px position
  embedding grid (so 224 checkpoints, and ones fine-tuned under the patch, load as they
  are); it is resampled to the image grid on the fly.
- `masked_cameras`: cameras whose image mask is False for every input (openpi's LIBERO
  configs feed a zero right-wrist image); their tokens are left out of the prefix, which
  is exact. A True mask for such a camera raises at run time.

Nothing here changes openpi's parameters. openpi itself is imported only when a function
here is called.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
from collections.abc import Iterator, Sequence

import jax
import numpy as np

from stmerge_jax.models import pi05, siglip
from stmerge_jax.schedule import MergeSchedule

OPENPI_RESOLUTION = (224, 224)
IMAGE_KEYS = pi05.IMAGE_KEYS  # openpi's camera names (openpi.models.model.IMAGE_KEYS)
_PATCHED: dict | None = None  # what enable() replaced: {(module, attribute): original}


def _openpi(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise ImportError(
            f"openpi_patch needs openpi's {name} (import failed: {e}). openpi is not on PyPI: install it from "
            "https://github.com/Physical-Intelligence/openpi (e.g. `pip install -e <openpi checkout>`), or put its "
            "src/ on PYTHONPATH") from e


@dataclasses.dataclass(frozen=True)
class PatchSettings:
    """What `enable` switched on (`settings()` returns it, or None when disabled)."""

    schedule: MergeSchedule
    resolution: tuple[int, int]
    masked_cameras: tuple[str, ...]


def enable(schedule: MergeSchedule = MergeSchedule(), *, resolution: Sequence[int] | None = None,
           masked_cameras: Sequence[str] = ()) -> PatchSettings:
    """Make openpi models built from now on merge with `schedule` (replaces an earlier `enable`).

    Args:
      schedule: where and how SigLIP merges (`stmerge_jax.schedule`); empty: openpi's SigLIP
        computation, run by our module.
      resolution: (H, W) of the images the models see; None: openpi's 224 x 224.
      masked_cameras: image keys whose tokens are dropped from the prefix (masks statically False).
    """
    if not isinstance(schedule, MergeSchedule):
        raise ValueError(f"schedule must be a stmerge_jax MergeSchedule, got {type(schedule).__name__}")
    resolution = tuple(OPENPI_RESOLUTION if resolution is None else resolution)
    if len(resolution) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 14
                                       for v in resolution):
        raise ValueError(f"resolution must be (H, W) ints >= 14, got {resolution!r}")
    masked_cameras = tuple(masked_cameras)
    if not all(isinstance(c, str) for c in masked_cameras):
        raise ValueError(f"masked_cameras must be image key strings, got {masked_cameras!r}")
    model = _openpi("openpi.models.model")
    unknown = set(masked_cameras) - set(model.IMAGE_KEYS)
    if unknown:
        raise ValueError(f"masked_cameras {sorted(unknown)} are not openpi image keys {model.IMAGE_KEYS}")
    siglip_module = _openpi("openpi.models.siglip")
    transforms = _openpi("openpi.transforms")
    settings = PatchSettings(schedule, resolution, masked_cameras)
    # A schedule that cannot run on openpi's So400m/14 grid fails here, not inside a model build.
    schedule.plan((1, resolution[0] // 14, resolution[1] // 14), siglip.VARIANTS["So400m"][1])

    disable()
    originals = {
        (siglip_module, "Module"): siglip_module.Module,
        (model, "IMAGE_RESOLUTION"): model.IMAGE_RESOLUTION,
        (model, "preprocess_observation"): model.preprocess_observation,
        (transforms, "ResizeImages"): transforms.ResizeImages,
    }
    siglip_module.Module = _siglip_factory(settings)
    model.IMAGE_RESOLUTION = resolution
    model.preprocess_observation = _preprocess(originals[(model, "preprocess_observation")], settings)
    transforms.ResizeImages = _resize(originals[(transforms, "ResizeImages")], resolution)
    global _PATCHED
    _PATCHED = {"originals": originals, "settings": settings}
    return settings


def disable() -> None:
    """Restore openpi's own functions (models built before keep what they were built with)."""
    global _PATCHED
    if _PATCHED is None:
        return
    for (module, name), original in _PATCHED["originals"].items():
        setattr(module, name, original)
    _PATCHED = None


def settings() -> PatchSettings | None:
    """The active settings, or None when the patch is off."""
    return None if _PATCHED is None else _PATCHED["settings"]


@contextlib.contextmanager
def enabled(schedule: MergeSchedule = MergeSchedule(), **kw) -> Iterator[PatchSettings]:
    """`with enabled(schedule): model = config.create(rng)`; restores the previous state on exit."""
    previous = settings()
    try:
        yield enable(schedule, **kw)
    finally:
        disable()
        if previous is not None:
            enable(previous.schedule, resolution=previous.resolution, masked_cameras=previous.masked_cameras)


def _siglip_factory(settings: PatchSettings):
    def Module(num_classes=None, *, variant=None, **kw):  # noqa: N802  (openpi's factory)
        patch = kw.get("patch_size") or siglip.decode_variant(variant).get("patch_size", (16, 16))
        posemb_grid = tuple(r // p for r, p in zip(OPENPI_RESOLUTION, patch))
        return siglip.Module(num_classes, variant=variant, **kw, schedule=settings.schedule, posemb_grid=posemb_grid)

    return Module


def _preprocess(original, settings: PatchSettings):
    def preprocess_observation(rng, observation, *, train=False, image_keys=None, image_resolution=None):
        model = _openpi("openpi.models.model")
        keys = model.IMAGE_KEYS if image_keys is None else image_keys
        out = original(rng, observation, train=train, image_keys=keys,
                       image_resolution=settings.resolution if image_resolution is None else image_resolution)
        if not settings.masked_cameras:
            return out
        for key in settings.masked_cameras:
            if key in out.image_masks:
                jax.debug.callback(functools.partial(_check_masked, key), out.image_masks[key])
        keep = [k for k in out.images if k not in settings.masked_cameras]
        return dataclasses.replace(out, images={k: out.images[k] for k in keep},
                                   image_masks={k: out.image_masks[k] for k in keep})

    return preprocess_observation


def _check_masked(key, mask):
    if np.any(mask):
        raise ValueError(f"camera {key!r} is dropped by openpi_patch (masked_cameras) but its image_mask is True")


def _resize(original, resolution):
    def ResizeImages(height, width):  # noqa: N802  (openpi's class name)
        if (height, width) == OPENPI_RESOLUTION:
            height, width = resolution
        return original(height, width)

    return ResizeImages


def report(model_config, schedule: MergeSchedule = MergeSchedule(), *, resolution: Sequence[int] | None = None,
           masked_cameras: Sequence[str] = (), num_steps: int = 10) -> dict:
    """Token counts and predicted FLOPs saving of an openpi `Pi0Config` (pi0 or pi0.5) under a schedule.

    Reads the config's variants, max_token_len, action_dim and action_horizon (openpi need
    not be installed); the vision tower is openpi's So400m/14 for every camera.
    """
    for field in ("paligemma_variant", "action_expert_variant", "max_token_len", "action_dim", "action_horizon"):
        if not hasattr(model_config, field):
            raise ValueError(f"report needs an openpi Pi0Config (pi0 or pi0.5); {type(model_config).__name__} "
                             f"has no {field!r}")
    config = pi05.Pi05Config(  # openpi's pi0.5 sizes with this config's shapes: the same FLOPs model and checks
        paligemma_variant=model_config.paligemma_variant.removesuffix("_lora"),
        action_expert_variant=model_config.action_expert_variant.removesuffix("_lora"),
        max_token_len=model_config.max_token_len, action_dim=model_config.action_dim,
        action_horizon=model_config.action_horizon, resolution=tuple(resolution or OPENPI_RESOLUTION),
        masked_cameras=tuple(masked_cameras), schedule=schedule)
    base, merged = dataclasses.replace(config, schedule=MergeSchedule()).flops(num_steps), config.flops(num_steps)
    resolution, cameras = config.resolution, len(config.prefix_cameras)
    return {
        "resolution": resolution, "cameras": cameras, "tokens_per_camera": merged["tokens_per_camera"],
        "tokens_per_camera_unmerged": base["tokens_per_camera"], "prefix_tokens": merged["prefix_tokens"],
        "tflops": merged["total"] / 1e12, "tflops_unmerged": base["total"] / 1e12,
        "predicted_speedup": base["total"] / merged["total"], "flops_saving": 1 - merged["total"] / base["total"],
    }
