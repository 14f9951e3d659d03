"""RGB cameras of the scenes: MuJoCo's classic OpenGL renderer, headless.

Chosen by measurement (docs/scenes.md): `mujoco.Renderer` through EGL (Mesa's llvmpipe on a
CPU machine) draws a primitive-only scene in about 3 ms at 224 px with shadows off, an order of
magnitude faster than MJX's own ray tracer on this CPU. It renders on the host, one image at a
time, from the simulated positions (qpos and the props' mocap poses), so a jitted rollout records
those and frames are drawn afterwards, or between jitted steps for a policy that needs pixels.

`eval` sets MUJOCO_GL=egl unless the caller chose a backend (osmesa works too).
"""

from __future__ import annotations

import mujoco
import numpy as np

CAMERAS = ("agentview", "wrist")
MAX_RESOLUTION = 1024  # the scenes' offscreen buffer
MIN_RESOLUTION = 16


class Renderer:
    """Draws the named cameras of one scene at `resolution` (square, px) for batches of states."""

    def __init__(self, mj_model: mujoco.MjModel, resolution: int, cameras: tuple[str, ...] = CAMERAS):
        if not isinstance(resolution, (int, np.integer)) or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
            raise ValueError(f"resolution must be an integer number of pixels in [{MIN_RESOLUTION}, "
                             f"{MAX_RESOLUTION}], got {resolution!r}")
        unknown = [c for c in cameras if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if unknown or not cameras:
            raise ValueError(f"unknown cameras {unknown or cameras}; the scene has {CAMERAS}")
        self.model, self.resolution, self.cameras = mj_model, int(resolution), tuple(cameras)
        self._data = mujoco.MjData(mj_model)
        self._gl = mujoco.Renderer(mj_model, self.resolution, self.resolution)

    def render(self, qpos, mocap_pos, mocap_quat, _segment: bool = False) -> dict[str, np.ndarray]:
        """qpos [B, nq], mocap_pos [B, nmocap, 3], mocap_quat [B, nmocap, 4] -> camera -> uint8 [B, R, R, 3]."""
        qpos, mocap_pos, mocap_quat = (np.asarray(a, np.float64) for a in (qpos, mocap_pos, mocap_quat))
        m = self.model
        if qpos.ndim != 2 or qpos.shape[1] != m.nq or mocap_pos.shape != (len(qpos), m.nmocap, 3) \
                or mocap_quat.shape != (len(qpos), m.nmocap, 4):
            raise ValueError(f"expected qpos [B, {m.nq}], mocap_pos [B, {m.nmocap}, 3], mocap_quat [B, {m.nmocap}, 4]; "
                             f"got {qpos.shape}, {mocap_pos.shape}, {mocap_quat.shape}")
        shape, dtype = ((), np.int32) if _segment else ((3,), np.uint8)
        out = {c: np.empty((len(qpos), self.resolution, self.resolution) + shape, dtype) for c in self.cameras}
        d = self._data
        for i in range(len(qpos)):
            d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos[i], mocap_pos[i], mocap_quat[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            for camera in self.cameras:
                self._gl.update_scene(d, camera)
                drawn = self._gl.render()
                if _segment:  # (object id, object type) per pixel: geoms to their bodies
                    geom = (drawn[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (drawn[..., 0] >= 0)
                    out[camera][i] = np.where(geom, m.geom_bodyid[np.maximum(drawn[..., 0], 0)], -1)
                else:
                    out[camera][i] = drawn
        return out

    def bodies(self, qpos, mocap_pos, mocap_quat) -> dict[str, np.ndarray]:
        """The body each pixel shows (segmentation; -1: none), camera -> int32 [B, R, R], same inputs as `render`."""
        self._gl.enable_segmentation_rendering()
        try:
            drawn = self.render(qpos, mocap_pos, mocap_quat, _segment=True)
        finally:
            self._gl.disable_segmentation_rendering()
        return drawn

    def render_state(self, state) -> dict[str, np.ndarray]:
        """Frames of a batched EnvState."""
        return self.render(state.data.qpos, state.data.mocap_pos, state.data.mocap_quat)

    def close(self) -> None:
        self._gl.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
