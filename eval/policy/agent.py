"""A trained policy as the scenes see it: a pi0.5-style model plus openpi's LIBERO input and output transforms.

openpi's `pi05_libero` maps the client's request to the model as follows, and so does `Agent`:
- agent view -> `base_0_rgb`, wrist -> `left_wrist_0_rgb`, `right_wrist_0_rgb` masked (left out of the
  prefix, `Pi05Config.masked_cameras`); uint8 frames at the model's resolution;
- the 8-D state quantile-normalised to [-1, 1] (q01 -> -1, q99 -> +1, openpi's formula) and padded
  to the model's action_dim; pi05_libero keeps it out of the prompt (`discrete_state_input=False`:
  pi0.5 reads the state nowhere else, so the policy acts from its cameras and the task), and so
  does an agent whose tokenizer has `discrete_state=False`; with True the prompt carries it as 256
  bins, pi0.5's discrete state (`stmerge_eval.data.tokenizer`);
- actions predicted quantile-normalised for `action_horizon` steps, un-normalised, cut to the
  environment's 7 dimensions. One departure from openpi: a dimension that is nearly constant
  between its quantiles but not beyond them (sparse turns) is normalised from its min and max
  (`Quantiles.of`).
The environment rejects actions outside [-1, 1]; a flow-matching policy overshoots its data's range
by a little, so `actions` clips to the action space and says which entries it clipped (the
evaluation reports their share).

An agent directory holds `policy/` (`checkpoints.save_policy`: config.json, params/) and
`agent.json` (tokenizer, normalisation statistics, flow steps).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_eval.data.tokenizer import SentencePieceTokenizer, Tokenizer, tokenizer_from_dict
from stmerge_eval.files import atomic_write
from stmerge_eval.sim.env import ACTION_DIM, STATE_DIM
from stmerge_jax import checkpoints
from stmerge_jax.models import pi05

CAMERAS = {"agentview": "base_0_rgb", "wrist": "left_wrist_0_rgb"}  # scene camera -> model image key
MASKED = ("right_wrist_0_rgb",)
_EPS = 1e-6  # openpi's quantile normalisation guard
SPARSE_RANGE = 0.05  # a quantile range under this share of the full range normalises from min and max


@dataclasses.dataclass(frozen=True)
class Quantiles:
    """Per-dimension values a quantity [D] is normalised from, q01 -> -1 and q99 -> +1 (openpi's NormStats
    for pi0.5)."""

    q01: np.ndarray
    q99: np.ndarray

    @classmethod
    def of(cls, x: np.ndarray) -> Quantiles:
        """openpi's 1% and 99% quantiles; except that a dimension whose quantile range is under
        `SPARSE_RANGE` of its full range (a yaw turned in a few steps of each episode: q01 = -0.01,
        q99 = 0.005, yet turns of 1) is normalised from its min and max, since openpi's formula would
        stretch its rare values a hundredfold and let them swamp the loss."""
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        q01, q99 = np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0)
        lo, hi = x.min(axis=0), x.max(axis=0)
        sparse = q99 - q01 < SPARSE_RANGE * (hi - lo)
        return cls(np.where(sparse, lo, q01), np.where(sparse, hi, q99))

    def normalize(self, x):
        return (x - self.q01) / (self.q99 - self.q01 + _EPS) * 2.0 - 1.0

    def unnormalize(self, x):
        return (x + 1.0) / 2.0 * (self.q99 - self.q01 + _EPS) + self.q01

    def to_dict(self) -> dict:
        return {"q01": np.asarray(self.q01).tolist(), "q99": np.asarray(self.q99).tolist()}

    @classmethod
    def from_dict(cls, data: dict, dim: int) -> Quantiles:
        q01, q99 = np.asarray(data["q01"], np.float64), np.asarray(data["q99"], np.float64)
        if q01.shape != (dim,) or q99.shape != (dim,) or not (np.isfinite(q01).all() and np.isfinite(q99).all()):
            raise ValueError(f"quantiles must be finite [{dim}] vectors, got {q01.shape} and {q99.shape}")
        return cls(q01, q99)


def model_config(base: pi05.Pi05Config, resolution: int, vocab_size: int, max_len: int) -> pi05.Pi05Config:
    """`base` with the scenes' cameras (right wrist masked), a square resolution and the tokenizer's sizes."""
    if base.action_dim < max(ACTION_DIM, STATE_DIM):
        raise ValueError(f"action_dim must be >= {max(ACTION_DIM, STATE_DIM)} (state and actions), "
                         f"got {base.action_dim}")
    return dataclasses.replace(base, cameras=(*CAMERAS.values(), *MASKED), masked_cameras=MASKED,
                               resolution=(resolution, resolution), vocab_size=vocab_size, max_token_len=max_len)


@dataclasses.dataclass(frozen=True)
class Agent:
    """Model, params and transforms; `observation` and `actions` run on the host, `sample` is jitted."""

    policy: pi05.Pi05
    params: dict
    tokenizer: Tokenizer | SentencePieceTokenizer
    state_stats: Quantiles
    action_stats: Quantiles
    num_steps: int = 10

    def __post_init__(self):
        c = self.policy.config
        if c.vocab_size != self.tokenizer.vocab_size or c.max_token_len != self.tokenizer.max_len:
            raise ValueError(f"the model's vocab_size/max_token_len ({c.vocab_size}, {c.max_token_len}) do not match "
                             f"the tokenizer's ({self.tokenizer.vocab_size}, {self.tokenizer.max_len})")
        if set(c.prefix_cameras) != set(CAMERAS.values()) or c.resolution[0] != c.resolution[1]:
            raise ValueError(f"the model must see {sorted(CAMERAS.values())} at a square resolution, got "
                             f"{c.prefix_cameras} at {c.resolution}")
        if isinstance(self.num_steps, bool) or not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise ValueError(f"num_steps must be an int >= 1, got {self.num_steps!r}")

    @property
    def resolution(self) -> int:
        return self.policy.config.resolution[0]

    @property
    def horizon(self) -> int:
        return self.policy.config.action_horizon

    def with_config(self, **changes) -> Agent:
        """The same weights under another static configuration (a merge schedule, a resolution)."""
        return dataclasses.replace(self, policy=pi05.Pi05(dataclasses.replace(self.policy.config, **changes)))

    # -- inputs and outputs ----------------------------------------------------------------------------------
    def observation(self, frames: Mapping[str, np.ndarray], robot_state, prompts: Sequence[str]) -> pi05.Observation:
        """Scene cameras uint8 [B, R, R, 3], robot state [B, 8] and B prompts -> the model's inputs."""
        state = np.asarray(robot_state, np.float64)
        if state.ndim != 2 or state.shape[1] != STATE_DIM or not np.isfinite(state).all():
            raise ValueError(f"robot_state must be finite [B, {STATE_DIM}], got shape {state.shape}")
        batch, r = len(state), self.resolution
        for name in CAMERAS:
            f = frames.get(name) if isinstance(frames, Mapping) else None
            if f is None or f.shape != (batch, r, r, 3) or f.dtype != np.uint8:
                raise ValueError(f"frames[{name!r}] must be uint8 [{batch}, {r}, {r}, 3] (the model's resolution), "
                                 f"got {None if f is None else (f.dtype, f.shape)}")
        norm = self.state_stats.normalize(state)
        ids, mask = self.tokenizer.encode(list(prompts), norm)
        images = {key: jnp.asarray(frames[name]) for name, key in CAMERAS.items()}  # uint8: the model scales it
        return pi05.Observation(images=images, image_masks={k: jnp.ones((batch,), bool) for k in images},
                                state=jnp.asarray(self._pad(norm), jnp.float32), tokenized_prompt=jnp.asarray(ids),
                                tokenized_prompt_mask=jnp.asarray(mask))

    def _pad(self, x: np.ndarray) -> np.ndarray:
        return np.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, self.policy.config.action_dim - x.shape[-1])])

    def model_actions(self, actions: np.ndarray) -> np.ndarray:
        """Environment actions [..., 7] -> the model's normalised, padded targets [..., action_dim]."""
        return self._pad(self.action_stats.normalize(np.asarray(actions, np.float64))).astype(np.float32)

    def actions(self, model_actions) -> tuple[np.ndarray, np.ndarray]:
        """The model's output [B, H, action_dim] -> environment actions [B, H, 7] in [-1, 1], and the mask
        [B, H, 7] of the entries that were clipped into that range."""
        a = self.action_stats.unnormalize(np.asarray(model_actions, np.float64)[..., :ACTION_DIM])
        return np.clip(a, -1.0, 1.0).astype(np.float32), np.abs(a) > 1

    def sample(self, rng: jax.Array, obs: pi05.Observation, noise=None) -> jax.Array:
        """The model's action chunk [B, H, action_dim] (normalised); noise [B, H, action_dim] or None (from rng)."""
        return self.policy.sample_actions(self.params, rng, obs, num_steps=self.num_steps, noise=noise)

    # -- files -----------------------------------------------------------------------------------------------
    def meta(self) -> dict:
        return {"tokenizer": self.tokenizer.to_dict(), "state_stats": self.state_stats.to_dict(),
                "action_stats": self.action_stats.to_dict(), "num_steps": self.num_steps}

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write a new agent directory (never over an existing one)."""
        path = pathlib.Path(path)
        checkpoints.save_policy(path / "policy", self.policy.config, self.params)
        atomic_write(path / "agent.json", json.dumps(self.meta(), indent=1).encode())
        return path


def load_agent(path: str | pathlib.Path, **overrides) -> Agent:
    """An agent directory read back; `overrides` replace model config fields (e.g. schedule, resolution)."""
    path = pathlib.Path(path)
    if not (path / "agent.json").is_file():
        raise ValueError(f"{path} is not an agent directory (no agent.json)")
    meta = json.loads((path / "agent.json").read_text())
    policy, params = checkpoints.load_policy(path / "policy", **overrides)
    return Agent(policy, params, tokenizer_from_dict(meta["tokenizer"]),
                 Quantiles.from_dict(meta["state_stats"], STATE_DIM),
                 Quantiles.from_dict(meta["action_stats"], ACTION_DIM), meta["num_steps"])


class AgentPolicy:
    """An agent served to openpi's LIBERO client (`openpi_patch.serve.PolicyServer`): one request is what
    openpi's `examples/libero/main.py` sends, {"observation/image", "observation/wrist_image": uint8
    [R, R, 3] at the agent's resolution, "observation/state": [8], "prompt": str}; the answer is
    {"actions": [horizon, 7]} in the environment's action space. Each call draws fresh noise."""

    KEYS = ("observation/image", "observation/wrist_image", "observation/state", "prompt")

    def __init__(self, agent: Agent, seed: int = 0):
        self.agent, self._rng, self._calls = agent, jax.random.key(seed), 0

    @property
    def metadata(self) -> dict:
        c = self.agent.policy.config
        return {"policy": "stmerge_eval.policy.agent", "resolution": self.agent.resolution, "action_horizon": c.action_horizon,
                "tokens_per_camera": c.tokens_per_camera, "schedule": c.schedule.to_dict()}

    def example(self) -> dict:
        r = self.agent.resolution
        return {"observation/image": np.zeros((r, r, 3), np.uint8), "observation/wrist_image":
                np.zeros((r, r, 3), np.uint8), "observation/state": np.zeros(STATE_DIM, np.float32),
                "prompt": "put the bowl on the plate"}

    def infer(self, request: Mapping) -> dict:
        return self.infer_prepared([self.prepare(request)])[0]

    def prepare(self, request: Mapping) -> pi05.Observation:
        """One request checked and turned into the model's inputs, batch 1 (ValueError naming the fault)."""
        if not isinstance(request, Mapping) or set(request) != set(self.KEYS):
            got = sorted(request) if isinstance(request, Mapping) else type(request).__name__
            raise ValueError(f"a request must have exactly the keys {list(self.KEYS)}, got {got}")
        prompt = request["prompt"]
        if not isinstance(prompt, str):
            raise ValueError(f"'prompt' must be a str, got {type(prompt).__name__}")
        frames = {"agentview": np.asarray(request["observation/image"])[None],
                  "wrist": np.asarray(request["observation/wrist_image"])[None]}
        return self.agent.observation(frames, np.asarray(request["observation/state"])[None], [prompt])

    def infer_prepared(self, prepared: list[pi05.Observation]) -> list[dict]:
        """Several prepared requests in one call, each with the noise of its own call number."""
        obs = jax.tree.map(lambda *xs: jnp.concatenate(xs), *prepared)
        c = self.agent.policy.config
        keys = jnp.stack([jax.random.fold_in(self._rng, self._calls + i) for i in range(len(prepared))])
        self._calls += len(prepared)
        noise = jax.vmap(lambda k: jax.random.normal(k, (c.action_horizon, c.action_dim)))(keys)
        actions, _ = self.agent.actions(self.agent.sample(keys[0], obs, noise))
        return [{"actions": a} for a in actions]