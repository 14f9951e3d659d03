"""Merge configuration: how tokens are partitioned and matched at a merge step.

A `MergeConfig` is static Python data (hashable, fixed at trace time); the number of
tokens a step removes, r, is passed beside it because it changes from layer to layer
while the matching rule usually does not.
"""

from __future__ import annotations

import dataclasses
import math

Triple = tuple[int, int, int]


def _triple(name: str, value, minimum: int) -> Triple:
    """An int or a 3-sequence of ints, each >= minimum, as a (t, y, x) tuple."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}")
    if isinstance(value, int):
        value = (value, value, value)
    try:
        value = tuple(value)
    except TypeError:
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}") from None
    if len(value) != 3 or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}")
    if min(value) < minimum:
        raise ValueError(f"{name} entries must be >= {minimum}, got {value!r}")
    return value


def _scale(name: str, value) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0 (or None for no prior), got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class MergeConfig:
    """How one merge step partitions and matches tokens.

    Attributes:
      stride: anchor spacing (st, sy, sx) in patches: the grid is cut into cells of
        st x sy x sx patches and one token per cell is an anchor (destination), the
        others are candidates (sources): K = st*sy*sx queues. (1, 1, 2) is ToMe's
        alternating bipartite split. Anchors never move, so the same config at every
        merge layer keeps the same anchors and lets the remaining candidates drain
        into them; a later step may coarsen the lattice with a multiple of the
        current stride (e.g. (1, 2, 2) then (1, 4, 4)).
      random_anchor: draw the anchor's offset in its cell per call from the PRNG key
        given to `merge` (one offset for the whole batch) instead of the cell centre.
      sigma: spatial scale of the Gaussian prior in patches; None: no spatial prior.
      sigma_t: temporal scale of the prior in frames/views; None: no temporal prior.
      separate_frames: never merge tokens of different t (e.g. different cameras).
      window: radius (t, y, x) in anchor cells of the local-window matcher (each
        candidate scores only the anchors of the cells within this radius of its
        own); None: dense matching against every anchor. An int means the same
        radius on all three axes.
      proportional_attention: the model adds log(size) to attention logits (ToMe).
      positional_correction: RoPE models average merged tokens' cos/sin
        (`positions.merged_rope`); models without RoPE ignore it.
    """

    stride: Triple = (1, 2, 2)
    random_anchor: bool = False
    sigma: float | None = None
    sigma_t: float | None = None
    separate_frames: bool = False
    window: Triple | None = None
    proportional_attention: bool = True
    positional_correction: bool = True

    def __post_init__(self):
        stride = _triple("stride", self.stride, 1)
        object.__setattr__(self, "stride", stride)
        if self.window is not None:
            object.__setattr__(self, "window", _triple("window", self.window, 0))
        object.__setattr__(self, "sigma", _scale("sigma", self.sigma))
        object.__setattr__(self, "sigma_t", _scale("sigma_t", self.sigma_t))
        if self.separate_frames and stride[0] != 1:
            raise ValueError(
                f"separate_frames=True needs stride[0] == 1 (every frame keeps its own anchors), got stride {stride}"
            )
        for flag in ("random_anchor", "separate_frames", "proportional_attention", "positional_correction"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be a bool, got {getattr(self, flag)!r}")

    @property
    def num_queues(self) -> int:
        """K: one anchor queue and K-1 candidate queues."""
        return math.prod(self.stride)


def tome_config() -> MergeConfig:
    """ToMe's bipartite soft matching: alternating split, no prior, dense matching."""
    return MergeConfig(stride=(1, 1, 2), positional_correction=False)


def ablation_configs(
    stride: Triple = (1, 2, 2), sigma: float = 2.0, sigma_t: float | None = None, window: Triple | int | None = None
) -> dict[str, MergeConfig]:
    """The stages of the paper's ablation, each one field away from the previous one.

    ToMe only -> + queue partitioning (stride) -> + spatio-temporal prior (sigma,
    sigma_t, and the local window it allows) -> + positional correction (RoPE).
    """
    tome = tome_config()
    queues = dataclasses.replace(tome, stride=stride)
    prior = dataclasses.replace(queues, sigma=sigma, sigma_t=sigma_t, window=window)
    return {
        "tome": tome,
        "+queues": queues,
        "+prior": prior,
        "+poscorr": dataclasses.replace(prior, positional_correction=True),
    }
