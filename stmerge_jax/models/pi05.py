"""The pi0.5 policy of openpi (`Pi0` with `pi05=True`), with ST-Merge inside its SigLIP.

The parameter tree is openpi's: `PaliGemma/img` (SigLIP, scan layout, head to the LM's
width), `PaliGemma/llm` (the two-expert decoder of `gemma.py`: PaliGemma's LM and the
action expert), `action_in_proj`, `time_mlp_in`, `time_mlp_out`, `action_out_proj`. An
openpi pi05 checkpoint's params load as they are (`checkpoints.restore_params`).

The prefix is every camera's image tokens (after SigLIP and its merge schedule), then the
prompt's embeddings; all of it attends to all of it (ar_mask False), masked cameras and
prompt padding excluded. The suffix is one token per action step, projected from the
noisy actions; it attends to the prefix and to itself. The flow-matching time conditions
the action expert's norms through adaRMS. Conventions as openpi's: t = 1 is noise, t = 0
the data; x_t = t * noise + (1 - t) * actions; the network predicts u = noise - actions;
sampling takes Euler steps dt = -1/num_steps from t = 1, reusing the prefix's KV cache.

Merging shrinks each camera's tokens to a count fixed by the schedule (static per
compile); masks, positions (cumsum(mask) - 1) and the KV cache follow from that count. A
camera listed in `masked_cameras` is statically masked for the whole configuration
(openpi's LIBERO configs feed a zero right-wrist image with mask False): it is left out
of the prefix, which is exact, since masked tokens are never attended to and do not move
the positions of the others.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.flops import ViTSize, policy_flops
from stmerge_jax.merge import pool, unmerge
from stmerge_jax.models import gemma, siglip
from stmerge_jax.positions import SEQUENCE_MODES, sequence_index
from stmerge_jax.schedule import MergeSchedule

IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
CHECKPOINT_RESOLUTION = (224, 224)  # openpi's; the position embedding keeps its grid at every resolution
PREFIX_MODES = ("merged", "unmerged", "averaged", "pooled")  # `Pi05Config.prefix`
LAYOUTS = ("stacked", "per-layer")  # `Pi05Config.layout`


@flax.struct.dataclass
class Observation:
    """A batch of model inputs, as openpi's `Observation` (its objects work here as they are).

    images: camera name -> (B, H, W, 3) float in [-1, 1]; image_masks: name -> (B,) bool
    (True: the image is valid; a missing mask means valid); state: (B, action_dim) (pi0.5
    reads the state from the prompt's tokens, so it only sets the batch);
    tokenized_prompt / tokenized_prompt_mask: (B, L) int / bool, or both None.
    """

    images: dict
    image_masks: dict
    state: jax.Array
    tokenized_prompt: jax.Array | None = None
    tokenized_prompt_mask: jax.Array | None = None

    @classmethod
    def from_dict(cls, data: Mapping) -> Observation:
        """openpi's dict form ({"image", "image_mask", "state", "tokenized_prompt", ...}); uint8 images -> [-1, 1]."""
        missing = {"image", "state"} - set(data)
        if missing:
            raise ValueError(f"observation dict lacks {sorted(missing)}; it has {sorted(data)}")
        if ("tokenized_prompt" in data) != ("tokenized_prompt_mask" in data):
            raise ValueError("tokenized_prompt and tokenized_prompt_mask must be given together")
        return cls(images={k: _to_float_image(v) for k, v in data["image"].items()},
                   image_masks=dict(data.get("image_mask", {})), state=data["state"],
                   tokenized_prompt=data.get("tokenized_prompt"),
                   tokenized_prompt_mask=data.get("tokenized_prompt_mask"))


def _to_float_image(image):
    if np.dtype(image.dtype) == np.uint8:
        return jnp.asarray(image, jnp.float32) / 255.0 * 2.0 - 1.0
    return image


@dataclasses.dataclass(frozen=True)
class Pi05Config:
    """Sizes and static settings of a pi0.5 policy (openpi's `Pi0Config(pi05=True)` plus ours).

    Attributes:
      vision: SigLIP variant ("So400m/14", as pi0.5) or a ViTSize (its num_classes is
        ignored: the head always maps to the LM's width).
      paligemma_variant, action_expert_variant: Gemma variant names (`gemma.VARIANTS`) or
        GemmaConfigs.
      action_dim, action_horizon, max_token_len: as openpi's (state has action_dim entries).
      dtype: activations' dtype, "bfloat16" (openpi's default) or "float32".
      vocab_size: rows of the token embedding (PaliGemma's 257152).
      cameras: image keys in prefix order.
      resolution: (H, W) of every camera image; the SigLIP position embedding stays at
        openpi's 224-px grid in the parameters and is resampled to this one on the fly.
      schedule: ST-Merge / ToMe schedule inside SigLIP (empty: openpi's model exactly).
      masked_cameras: cameras whose mask is False for every input of this configuration;
        they are left out of the prefix (exact) and their images may be omitted.
      query_chunk: the decoder's attention takes queries in blocks of this many, which
        bounds its logits' memory at high resolution (`gemma.attend`; the same result up to
        float rounding); None: all at once, as openpi.
      vision_query_chunk: the same for SigLIP's attention (at 1024 px a camera's logits are 1.8 GB
        at once); None: all at once, as openpi.
      prefix: what the language model reads of each camera under the schedule. "merged": the merged
        tokens (the method). Diagnoses that split merging's effect: "unmerged", the tokens merged
        inside SigLIP and broadcast back onto the patch grid before the LM (the encoder's share:
        the LM reads every position, nothing is saved there); "averaged", the unmerged SigLIP's
        tokens averaged over the groups the merge forms (the LM's share: clean features, fewer
        tokens; SigLIP runs twice); "pooled", those averages broadcast back onto the grid (what the
        groups' averaging loses, with the LM reading every position as it was trained to).
      size_bias: proportional attention in the LM: each image token's key is weighted by log(patches it
        stands for), in the prefix pass and where the action expert reads it.
      lm_positions: the LM's RoPE positions of a merged camera's tokens (`positions.sequence_index`).
        "sequential": openpi's cumsum(mask) - 1 over the prefix as it is, so under merging every later image
        token, the prompt and the actions move to positions the LM never saw them at. "anchor" / "centroid":
        each token at its anchor patch's / its centroid's raster index in the camera's full grid, which keeps
        every camera's span, the prompt and the actions where the unmerged model has them; "sorted": the
        tokens numbered in the raster order of their centroids. Only with the "merged" and "averaged" prefixes.
      layout: how SigLIP's and the decoder's layers hold their parameters. "stacked": openpi's tree (layers on a
        leading depth axis, run as scans). "per-layer": each layer its own (`convert_layout` maps a stacked tree,
        e.g. an openpi checkpoint, to it), which on CPU saves the copy of every layer's weights out of the stack
        on every call (`stmerge-bench-pi05 --layouts`).
    """

    vision: str | ViTSize = "So400m/14"
    paligemma_variant: str | gemma.GemmaConfig = "gemma_2b"
    action_expert_variant: str | gemma.GemmaConfig = "gemma_300m"
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int = 200
    dtype: str = "bfloat16"
    vocab_size: int = gemma.PALIGEMMA_VOCAB_SIZE
    cameras: tuple[str, ...] = IMAGE_KEYS
    resolution: tuple[int, int] = CHECKPOINT_RESOLUTION
    schedule: MergeSchedule = MergeSchedule()
    masked_cameras: tuple[str, ...] = ()
    query_chunk: int | None = 2048
    vision_query_chunk: int | None = None
    prefix: str = "merged"
    size_bias: bool = False
    lm_positions: str = "sequential"
    layout: str = "stacked"

    def __post_init__(self):
        for name in ("action_dim", "action_horizon", "max_token_len", "vocab_size", "query_chunk",
                     "vision_query_chunk"):
            value = getattr(self, name)
            if name.endswith("query_chunk") and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "masked_cameras", tuple(self.masked_cameras))
        object.__setattr__(self, "resolution", tuple(self.resolution))
        if not self.cameras or len(set(self.cameras)) != len(self.cameras) or not all(
                isinstance(c, str) for c in self.cameras):
            raise ValueError(f"cameras must be distinct names, at least one, got {self.cameras!r}")
        unknown = set(self.masked_cameras) - set(self.cameras)
        if unknown:
            raise ValueError(f"masked_cameras {sorted(unknown)} are not among cameras {self.cameras}")
        if len(self.resolution) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in self.resolution):
            raise ValueError(f"resolution must be (H, W) ints, got {self.resolution!r}")
        if not isinstance(self.schedule, MergeSchedule):
            raise ValueError(f"schedule must be a MergeSchedule, got {type(self.schedule).__name__}")
        if self.prefix not in PREFIX_MODES:
            raise ValueError(f"prefix must be one of {PREFIX_MODES}, got {self.prefix!r}")
        if not isinstance(self.size_bias, bool):
            raise ValueError(f"size_bias must be a bool, got {self.size_bias!r}")
        if self.lm_positions not in SEQUENCE_MODES:
            raise ValueError(f"lm_positions must be one of {SEQUENCE_MODES}, got {self.lm_positions!r}")
        if self.lm_positions != "sequential" and self.prefix not in ("merged", "averaged"):
            raise ValueError(f"lm_positions={self.lm_positions!r} places merged tokens; the {self.prefix!r} prefix "
                             f"has every patch's token: use 'sequential'")
        if not isinstance(self.vision, (str, ViTSize)):
            raise ValueError(f"vision must be a SigLIP variant name or a ViTSize, got {self.vision!r}")
        lm, expert = self.lm, self.expert  # resolves and checks the variants
        if (lm.depth, lm.num_heads, lm.num_kv_heads, lm.head_dim) != (
                expert.depth, expert.num_heads, expert.num_kv_heads, expert.head_dim):
            raise ValueError(f"the LM {lm} and the action expert {expert} must share depth, heads and head_dim")
        if expert.width % 2:
            raise ValueError(f"the action expert's width must be even (sine-cosine time embedding), got {expert.width}")
        ph, pw = self.vision_size.patch
        if self.resolution[0] < ph or self.resolution[1] < pw:
            raise ValueError(f"resolution {self.resolution} is smaller than one {ph}x{pw} patch")
        try:
            self.schedule.plan(self.grid, self.vision_size.depth)
        except ValueError as e:
            raise ValueError(f"the merge schedule does not fit {self.resolution} px (grid {self.grid}): {e}") from None

    def to_dict(self) -> dict:
        """JSON-ready form (what `checkpoints.save_policy` writes beside the params)."""
        out = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, (ViTSize, gemma.GemmaConfig)):
                value = dataclasses.asdict(value)
            elif isinstance(value, MergeSchedule):
                value = value.to_dict()
            elif isinstance(value, tuple):
                value = list(value)
            out[field.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Pi05Config:
        """Inverse of `to_dict`; unknown keys are an error."""
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown Pi05Config fields {sorted(unknown)}")
        kw = dict(data)
        if isinstance(kw.get("vision"), dict):
            kw["vision"] = ViTSize(**{**kw["vision"], "patch": tuple(kw["vision"]["patch"])})
        for name in ("paligemma_variant", "action_expert_variant"):
            if isinstance(kw.get(name), dict):
                kw[name] = gemma.GemmaConfig(**kw[name])
        if "schedule" in kw:
            kw["schedule"] = MergeSchedule.from_dict(kw["schedule"])
        return cls(**kw)

    @property
    def lm(self) -> gemma.GemmaConfig:
        return gemma.get_config(self.paligemma_variant)

    @property
    def expert(self) -> gemma.GemmaConfig:
        return gemma.get_config(self.action_expert_variant)

    @property
    def vision_size(self) -> ViTSize:
        if isinstance(self.vision, str):
            sizes = siglip.decode_variant(self.vision)
            if "patch_size" not in sizes:
                raise ValueError(f"vision variant {self.vision!r} needs a patch size, e.g. 'So400m/14'")
            size = ViTSize(sizes["width"], sizes["depth"], sizes["mlp_dim"], sizes["num_heads"], sizes["patch_size"])
        else:
            size = self.vision
        return dataclasses.replace(size, num_classes=self.lm.width)

    @property
    def grid(self) -> tuple[int, int, int]:
        """One camera's (1, h, w) patch grid."""
        ph, pw = self.vision_size.patch
        return (1, self.resolution[0] // ph, self.resolution[1] // pw)

    @property
    def tokens_per_camera(self) -> int:
        """Image tokens per camera in the prefix (after the schedule; all of them with prefixes that unmerge)."""
        plan = self.schedule.plan(self.grid, self.vision_size.depth)
        return plan[-1][1] if plan and self.prefix in ("merged", "averaged") else math.prod(self.grid)

    @property
    def prefix_cameras(self) -> tuple[str, ...]:
        return tuple(c for c in self.cameras if c not in self.masked_cameras)

    def flops(self, num_steps: int = 10) -> dict:
        """Analytic FLOPs of one example's `sample_actions` (`flops.policy_flops`), prompt at max_token_len; the
        diagnostic prefixes count what they run (the LM at every position, or SigLIP twice)."""
        def count(schedule):
            return policy_flops(self.vision_size, self.lm, self.expert, self.grid, len(self.prefix_cameras),
                                self.max_token_len, self.action_dim, self.action_horizon, num_steps, schedule)

        out, clean = count(self.schedule), count(MergeSchedule())
        if self.prefix == "unmerged":  # SigLIP merged, everything after it at full length
            out = {**clean, "vision": out["vision"], "total": clean["total"] - clean["vision"] + out["vision"]}
        elif self.prefix == "averaged":  # the clean SigLIP as well as the merged one
            out = {**out, "vision": out["vision"] + clean["vision"], "total": out["total"] + clean["vision"]}
        elif self.prefix == "pooled":  # both SigLIPs, everything after them at full length
            out = {**clean, "vision": out["vision"] + clean["vision"], "total": clean["total"] + out["vision"]}
        return out


def convert_layout(params: dict, layout: str) -> dict:
    """A policy's parameter tree in `layout` (`Pi05Config.layout`): SigLIP's and the decoder's layers stacked (openpi's
    tree) or per layer; the other entries unchanged."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if not isinstance(params, dict) or not isinstance(params.get("PaliGemma"), dict):
        raise ValueError("params must be a pi0.5 parameter tree with a 'PaliGemma' entry")
    scan = layout == "stacked"
    paligemma = {**params["PaliGemma"], "img": siglip.convert_layout(params["PaliGemma"]["img"], scan),
                 "llm": gemma.convert_layout(params["PaliGemma"]["llm"], scan)}
    return {**params, "PaliGemma": paligemma}


def make_attn_mask(input_mask: jax.Array, ar_mask: jax.Array) -> jax.Array:
    """big_vision's prefix-LM mask: token i sees valid token j iff cumsum(ar)[j] <= cumsum(ar)[i].

    input_mask: (B, N) bool, False for padding; ar_mask: (N,) or (B, N) bool, True where
    earlier tokens may not see this one (a new causal block starts). Returns (B, N, N).
    """
    ar = jnp.broadcast_to(ar_mask, input_mask.shape)
    block = jnp.cumsum(ar, axis=1)
    visible = block[:, None, :] <= block[:, :, None]
    return visible & input_mask[:, None, :] & input_mask[:, :, None]


def time_embedding(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Sine-cosine embedding (B, dim) of scalar times t (B,), periods geometric in [min, max]."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angles = jnp.einsum("i,j->ij", t, 2 * jnp.pi / period, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def _linear(p, x):
    return jnp.dot(x, p["kernel"]) + p["bias"]


def _check_masked(key, mask):
    if np.any(np.asarray(mask)):
        raise ValueError(f"camera {key!r} is in masked_cameras but its image_mask is True for some example")


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


@dataclasses.dataclass(frozen=True)
class Pi05:
    """The policy: pure functions of (params, inputs); hashable, so it is a static jit argument.

    Public methods check their inputs (shapes and dtypes always; value ranges where the
    values are concrete) and then run jitted code; they also work inside a caller's jit
    or grad.
    """

    config: Pi05Config

    @property
    def img(self) -> nn.Module:
        c, v = self.config, self.config.vision_size
        return siglip.Module(num_classes=v.num_classes, patch_size=v.patch, width=v.width, depth=v.depth,
                             mlp_dim=v.mlp_dim, num_heads=v.num_heads, pool_type="none", scan=c.layout == "stacked",
                             dtype_mm=c.dtype, schedule=c.schedule, query_chunk=c.vision_query_chunk,
                             posemb_grid=tuple(r // p for r, p in zip(CHECKPOINT_RESOLUTION, v.patch)))

    @property
    def llm(self) -> nn.Module:
        c = self.config
        return gemma.Module(configs=(c.lm, c.expert), adarms=(False, True), embed_dtype=c.dtype,
                            vocab_size=c.vocab_size, query_chunk=c.query_chunk, scan=c.layout == "stacked")

    def init(self, rng: jax.Array) -> dict:
        """Freshly initialised parameters with openpi's tree, names and initialisers."""
        return self._init(rng)

    @functools.partial(jax.jit, static_argnums=0)
    def _init(self, rng):
        c = self.config
        keys = jax.random.split(rng, 6)
        image = jnp.zeros((1, *c.resolution, 3), jnp.float32)
        img = self.img.init({"params": keys[0], "merge": keys[0]}, image)["params"]
        llm = self.llm.init(keys[1], method="init_all")["params"]
        width = c.expert.width

        def dense(key, n_in, n_out):
            return nn.Dense(n_out).init(key, jnp.zeros((1, n_in)))["params"]

        return {
            "PaliGemma": {"img": img, "llm": llm},
            "action_in_proj": dense(keys[2], c.action_dim, width),
            "time_mlp_in": dense(keys[3], width, width),
            "time_mlp_out": dense(keys[4], width, width),
            "action_out_proj": dense(keys[5], width, c.action_dim),
        }

    # -- inputs -------------------------------------------------------------------------------------------------

    def check_observation(self, obs) -> Observation:
        """Validated inputs for the prefix cameras: images float32, masks bool; raises ValueError."""
        c = self.config
        if isinstance(obs, Mapping):
            obs = Observation.from_dict(obs)
        for field in ("images", "image_masks", "state"):
            if not hasattr(obs, field):
                raise ValueError(f"observation has no {field!r}: pass an Observation or openpi's dict form")
        images, masks = dict(obs.images), dict(obs.image_masks or {})
        state = obs.state
        if np.ndim(state) != 2 or np.shape(state)[1] != c.action_dim:
            raise ValueError(f"state must be (B, {c.action_dim}), got shape {np.shape(state)}")
        batch = np.shape(state)[0]
        missing = [k for k in c.prefix_cameras if k not in images]
        unknown = sorted(set(images) - set(c.cameras))
        if missing or unknown:
            raise ValueError(f"images must have keys {list(c.prefix_cameras)} (optionally {list(c.masked_cameras)}); "
                             f"got {sorted(images)}: missing {missing}, unknown {unknown}")
        unknown = sorted(set(masks) - set(images))
        if unknown:
            raise ValueError(f"image_masks {unknown} name no image; images are {sorted(images)}")
        for key in c.masked_cameras:
            if key not in masks:
                continue
            if _is_traced(masks[key]):  # inside a caller's jit: checked when it runs
                jax.debug.callback(functools.partial(_check_masked, key), masks[key])
            else:
                _check_masked(key, masks[key])
        out_images, out_masks = {}, {}
        for key in c.prefix_cameras:
            out_images[key] = self._check_image(key, images[key], batch)
            mask = masks.get(key)
            if mask is None:
                mask = jnp.ones((batch,), bool)  # openpi: a missing mask means valid
            if np.shape(mask) != (batch,) or np.dtype(mask.dtype) != np.bool_:
                raise ValueError(f"image_masks[{key!r}] must be bool ({batch},), got {np.dtype(mask.dtype)} "
                                 f"{np.shape(mask)}")
            out_masks[key] = jnp.asarray(mask)
        prompt, prompt_mask = obs.tokenized_prompt, obs.tokenized_prompt_mask
        if (prompt is None) != (prompt_mask is None):
            raise ValueError("tokenized_prompt and tokenized_prompt_mask must be given together")
        if prompt is not None:
            if np.ndim(prompt) != 2 or np.shape(prompt)[0] != batch or not np.issubdtype(prompt.dtype, np.integer):
                raise ValueError(f"tokenized_prompt must be int ({batch}, L), got {prompt.dtype} {np.shape(prompt)}")
            if np.shape(prompt)[1] > c.max_token_len:
                raise ValueError(f"the prompt has {np.shape(prompt)[1]} tokens, more than max_token_len="
                                 f"{c.max_token_len}")
            if np.shape(prompt_mask) != np.shape(prompt) or np.dtype(prompt_mask.dtype) != np.bool_:
                raise ValueError(f"tokenized_prompt_mask must be bool {np.shape(prompt)}, got "
                                 f"{np.dtype(prompt_mask.dtype)} {np.shape(prompt_mask)}")
            if not _is_traced(prompt) and np.size(prompt):
                ids = np.asarray(prompt)  # host-side, also while a caller's jit traces around concrete inputs
                if ids.min() < 0 or ids.max() >= c.vocab_size:
                    raise ValueError(f"token ids must be in [0, {c.vocab_size}), got [{ids.min()}, {ids.max()}]")
            prompt, prompt_mask = jnp.asarray(prompt, jnp.int32), jnp.asarray(prompt_mask)
        return Observation(out_images, out_masks, jnp.asarray(state, jnp.float32), prompt, prompt_mask)

    def _check_image(self, key, image, batch):
        c = self.config
        shape = (batch, *c.resolution, 3)
        if np.shape(image) != shape:
            raise ValueError(f"images[{key!r}] must be {shape} (B, H, W, 3) at the configured resolution, "
                             f"got {np.shape(image)}")
        dtype = np.dtype(image.dtype)
        if dtype == np.uint8:
            return _to_float_image(image)
        if not np.issubdtype(dtype, np.floating) and dtype != jnp.bfloat16:
            raise ValueError(f"images[{key!r}] must be float in [-1, 1] or uint8, got {dtype}")
        if not _is_traced(image):
            values = np.asarray(image)  # host-side, also while a caller's jit traces around concrete inputs
            lo, hi = float(values.min()), float(values.max())
            if not (-1.0 - 1e-5 <= lo and hi <= 1.0 + 1e-5):
                raise ValueError(f"images[{key!r}] must be in [-1, 1], got values in [{lo:.4g}, {hi:.4g}]")
        return jnp.asarray(image, jnp.float32)

    def _check_actions(self, name, actions, batch):
        c = self.config
        shape = (batch, c.action_horizon, c.action_dim)
        if np.shape(actions) != shape or not jnp.issubdtype(actions.dtype, jnp.floating):
            raise ValueError(f"{name} must be float {shape} (B, action_horizon, action_dim), got "
                             f"{getattr(actions, 'dtype', type(actions).__name__)} {np.shape(actions)}")
        return jnp.asarray(actions, jnp.float32)

    # -- prefix and suffix ---------------------------------------------------------------------------------------

    def embed_prefix(self, params, obs, rng=None):
        """Tokens (B, P, D), input mask (B, P) and ar_mask (P,) of the prefix (openpi's `embed_prefix`).

        rng seeds the schedule's random anchors (needed only if a step draws them).
        """
        return self._embed_prefix(params, self.check_observation(obs), self._merge_rng(rng), False)[:3]

    def image_keys(self, params, obs, rng=None) -> list[jax.Array]:
        """SigLIP's attention keys in each layer, under the config's schedule: per layer (B, C, N, heads, head_dim)
        for the prefix's C cameras in turn (N: the tokens that layer sees). What merging compares."""
        if not self.config.prefix_cameras:
            raise ValueError("the config has no prefix cameras: there are no image keys")
        return self._image_keys(params, self.check_observation(obs), self._merge_rng(rng))

    @functools.partial(jax.jit, static_argnums=(0,))
    def _image_keys(self, params, obs, rng):
        views = jnp.stack([obs.images[k] for k in self.config.prefix_cameras], axis=1)  # (B, C, H, W, 3)
        _, out = self.img.apply({"params": params["PaliGemma"]["img"]}, views, rngs={"merge": rng})
        keys = [out["encoder"][f"block{i:02d}"]["keys"] for i in range(len(out["encoder"]))]
        return [k.reshape(views.shape[:2] + k.shape[1:]) for k in keys]

    def _merge_rng(self, rng):
        if rng is None and any(s.config.random_anchor for s in self.config.schedule.steps):
            raise ValueError("the merge schedule draws random anchors: pass an rng")
        return jax.random.key(0) if rng is None else rng

    @functools.partial(jax.jit, static_argnums=(0, 4))
    def _embed_prefix(self, params, obs, rng, train):
        c = self.config
        tokens, masks, biases = [], [], []
        batch = obs.state.shape[0]
        span = jnp.zeros((batch,), jnp.int32)  # the positions the cameras take, before the prompt
        image_positions = None
        if c.prefix_cameras:
            views = jnp.stack([obs.images[k] for k in c.prefix_cameras], axis=1)  # (B, C, H, W, 3)
            # train=True checkpoints SigLIP's layer activations for the backward pass (pi0.5 has no dropout)
            image_tokens, out = self.img.apply({"params": params["PaliGemma"]["img"]}, views, train=train,
                                               rngs={"merge": rng})
            if c.prefix != "merged" and c.schedule.steps:
                image_tokens = self._diagnostic_prefix(params, views, image_tokens, out["merge_state"], train)
            tokens.append(image_tokens)
            n = c.tokens_per_camera
            masks += [jnp.repeat(obs.image_masks[k][:, None], n, axis=1) for k in c.prefix_cameras]
            if c.size_bias:  # log(patches per token), the cameras' tokens in turn; 0 for the prompt's
                sizes = out["merge_state"].size if c.prefix in ("merged", "averaged") else \
                    jnp.ones((views.shape[0] * views.shape[1], n), jnp.float32)
                biases.append(jnp.log(sizes).reshape(views.shape[0], -1))
            if c.lm_positions != "sequential":
                state = out["merge_state"]
                index, width = sequence_index(state.root, state.pos, state.grid, c.lm_positions)
                valid = jnp.stack([obs.image_masks[k] for k in c.prefix_cameras], axis=1).astype(jnp.int32) * width
                offsets = jnp.cumsum(valid, axis=1) - valid  # (B, C): a masked camera takes no positions
                index = index.reshape(batch, len(c.prefix_cameras), n)
                image_positions = (offsets[:, :, None] + index).reshape(batch, -1)
                span = jnp.sum(valid, axis=1)
        if obs.tokenized_prompt is not None:
            tokens.append(self.llm.apply({"params": params["PaliGemma"]["llm"]}, obs.tokenized_prompt, method="embed"))
            masks.append(obs.tokenized_prompt_mask)
        tokens = jnp.concatenate([t.astype(c.dtype) for t in tokens], axis=1)
        mask = jnp.concatenate(masks, axis=1)
        bias = None
        if biases:
            bias = jnp.concatenate(biases + [jnp.zeros((mask.shape[0], mask.shape[1] - biases[0].shape[1]))], axis=1)
        if image_positions is None:  # openpi's
            positions, next_position = jnp.cumsum(mask, axis=1) - 1, jnp.sum(mask, axis=1)
        else:
            prompt = masks[-1] if obs.tokenized_prompt is not None else jnp.zeros((batch, 0), bool)
            positions = jnp.concatenate([image_positions, span[:, None] + jnp.cumsum(prompt, axis=1) - 1], axis=1)
            next_position = span + jnp.sum(prompt, axis=1)
        return tokens, mask, jnp.zeros(mask.shape[1], bool), bias, positions, next_position

    def _diagnostic_prefix(self, params, views, merged, state, train):
        """The image tokens (B, C * n, D) of a diagnostic prefix (see `Pi05Config.prefix`)."""
        b, cams = views.shape[:2]
        merged = merged.reshape(b * cams, state.num_tokens, -1)
        if self.config.prefix == "unmerged":
            return unmerge(merged, state).reshape(b, -1, merged.shape[-1])
        clean_module = self.img.clone(schedule=MergeSchedule())
        clean, _ = clean_module.apply({"params": params["PaliGemma"]["img"]}, views, train=train)
        averaged = pool(clean.reshape(b * cams, -1, clean.shape[-1]), state)
        if self.config.prefix == "pooled":
            averaged = unmerge(averaged, state)
        return averaged.reshape(b, -1, clean.shape[-1])

    def _embed_suffix(self, params, x_t, time):
        """Action tokens (B, A, D_e) and the adaRMS condition (B, D_e) for noisy actions at times (B,)."""
        tokens = _linear(params["action_in_proj"], x_t)
        emb = time_embedding(time, tokens.shape[-1])
        cond = nn.swish(_linear(params["time_mlp_out"], nn.swish(_linear(params["time_mlp_in"], emb))))
        return tokens, cond

    # -- training ------------------------------------------------------------------------------------------------

    def compute_loss(self, params, rng, obs, actions, *, train: bool = False, noise_samples: int = 1):
        """Flow-matching loss per example and action step, (B, action_horizon), as openpi's.

        time ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = time * noise + (1 - time) * actions, target
        noise - actions. noise_samples > 1 draws that many (noise, time) pairs per example and averages
        their losses: the prefix (most of the compute) runs once and the action expert once per pair on
        its KV cache, so a batch teaches the expert more for little extra cost; 1 is openpi's loss.
        `train` turns on SigLIP's activation checkpointing (image augmentation belongs to the data pipeline).
        """
        if isinstance(noise_samples, bool) or not isinstance(noise_samples, int) or noise_samples < 1:
            raise ValueError(f"noise_samples must be an int >= 1, got {noise_samples!r}")
        obs = self.check_observation(obs)
        actions = self._check_actions("actions", actions, obs.state.shape[0])
        return self._compute_loss(params, rng, obs, actions, train, noise_samples)

    @functools.partial(jax.jit, static_argnums=(0, 5, 6))
    def _compute_loss(self, params, rng, obs, actions, train, samples):
        merge_rng, noise_rng, time_rng = jax.random.split(rng, 3)  # openpi's split (its first key augments)
        batch = actions.shape[0]
        # pair k of example b sits at row k * batch + b; with one pair these are openpi's draws
        noise = jax.random.normal(noise_rng, (samples * batch, *actions.shape[1:]))
        time = jax.random.beta(time_rng, 1.5, 1, (samples * batch,)) * 0.999 + 0.001
        actions = jnp.tile(actions, (samples, 1, 1))
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        kv, mask, bias, next_position = self._prefill(params, obs, merge_rng, train)
        # the prefix cannot see the suffix, so its cache serves every pair as the joint pass would
        cache = (jax.tree.map(lambda a: jnp.concatenate([a] * samples, axis=1), kv), jnp.tile(mask, (samples, 1)),
                 None if bias is None else jnp.tile(bias, (samples, 1)), jnp.tile(next_position, samples))
        v_t = self._velocity(params, cache, x_t, time)
        loss = jnp.mean(jnp.square(v_t - (noise - actions)), axis=-1)
        return jnp.mean(loss.reshape(samples, batch, -1), axis=0)

    def _suffix_ar(self):
        # the action tokens form one new block: the prefix cannot see them, they see each other
        return jnp.arange(self.config.action_horizon) == 0

    # -- inference -----------------------------------------------------------------------------------------------

    def sample_actions(self, params, rng, obs, *, num_steps: int = 10, noise=None):
        """Actions (B, action_horizon, action_dim) by num_steps Euler steps from noise at t = 1 to t = 0.

        noise: (B, action_horizon, action_dim), or None to draw it from rng (openpi's use).
        """
        if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
        obs = self.check_observation(obs)
        batch = obs.state.shape[0]
        c = self.config
        if noise is None:
            noise = jax.random.normal(rng, (batch, c.action_horizon, c.action_dim))
        noise = self._check_actions("noise", noise, batch)
        return self._sample_actions(params, rng, obs, noise, num_steps)

    @functools.partial(jax.jit, static_argnums=(0, 5))
    def _sample_actions(self, params, rng, obs, noise, num_steps):
        cache = self._prefill(params, obs, jax.random.fold_in(rng, 1), False)  # rng itself draws openpi's noise
        dt = -1.0 / num_steps
        flow, flow_params = self.flow, self.flow_params(params)

        def step(_, carry):
            x_t, time = carry
            velocity = flow._velocity(flow_params, cache, x_t, jnp.broadcast_to(time, x_t.shape[:1]))
            return x_t + dt * velocity, time + dt

        return jax.lax.fori_loop(0, num_steps, step, (noise, jnp.float32(1.0)))[0]

    @property
    def flow(self) -> Pi05:
        """The policy that `sample_actions` runs its flow steps (`velocity`) with, on `flow_params(params)`."""
        if self.config.layout != "stacked":
            return self
        return dataclasses.replace(self, config=dataclasses.replace(self.config, layout="per-layer"))

    def flow_params(self, params) -> dict:
        """The parameters of the flow steps (`flow`). A stacked tree's action expert is cut out of the stack once, a
        layer at a time (1.7 GB at full size in float32), since a scan over stacked layers copies every layer's
        weights out of the stack on every step; a per-layer tree is used as it is. Same values either way."""
        paligemma = params.get("PaliGemma") if isinstance(params, dict) else None
        if not isinstance(paligemma, dict) or "llm" not in paligemma:
            raise ValueError("params must be a pi0.5 parameter tree with a 'PaliGemma' entry holding 'llm'")
        if self.config.layout != "stacked":
            return params
        llm = gemma.convert_layout(gemma.expert_params(params["PaliGemma"]["llm"], 1), scan=False)
        return {k: v for k, v in params.items() if k != "PaliGemma"} | {"PaliGemma": {"llm": llm}}

    def prefill(self, params, obs, rng=None):
        """The prefix's (KV cache, input mask, key bias or None, the actions' first position (B,)), computed once
        per observation."""
        return self._prefill(params, self.check_observation(obs), self._merge_rng(rng), False)

    @functools.partial(jax.jit, static_argnums=(0, 4))
    def _prefill(self, params, obs, rng, train):
        tokens, mask, ar, bias, positions, next_position = self._embed_prefix(params, obs, rng, train)
        _, kv = self.llm.apply({"params": params["PaliGemma"]["llm"]}, [tokens, None], positions,
                               make_attn_mask(mask, ar), key_bias=bias)
        return kv, mask, bias, next_position

    def velocity(self, params, cache, x_t, time):
        """The network's velocity (B, action_horizon, action_dim) at noisy actions x_t and times (B,)."""
        x_t = self._check_actions("x_t", x_t, cache[1].shape[0])
        if np.shape(time) != (x_t.shape[0],):
            raise ValueError(f"time must be ({x_t.shape[0]},), got {np.shape(time)}")
        return self._velocity(params, cache, x_t, jnp.asarray(time, jnp.float32))

    @functools.partial(jax.jit, static_argnums=0)
    def _velocity(self, params, cache, x_t, time):
        kv, prefix_mask, prefix_bias, next_position = cache
        suffix, cond = self._embed_suffix(params, x_t, time)
        batch, length = suffix.shape[:2]
        suffix_mask = jnp.ones((batch, length), bool)
        mask = jnp.concatenate([jnp.broadcast_to(prefix_mask[:, None, :], (batch, length, prefix_mask.shape[1])),
                                make_attn_mask(suffix_mask, self._suffix_ar())], axis=-1)
        positions = next_position[:, None] + jnp.cumsum(suffix_mask, axis=-1) - 1
        bias = None if prefix_bias is None else jnp.concatenate([prefix_bias, jnp.zeros((batch, length))], axis=1)
        (_, out), _ = self.llm.apply({"params": params["PaliGemma"]["llm"]}, [None, suffix], positions, mask,
                                     [None, cond], kv_cache=kv, key_bias=bias)
        return _linear(params["action_out_proj"], out)
