"""What each patch shows (`stmerge_eval.sim.segments`), and datasets that carry it (`stmerge-demos --rerender
--segments-patch`)."""

import numpy as np
import pytest

from stmerge_eval.sim import segments

B = segments.BACKGROUND


def test_patch_labels_take_each_patchs_majority_body():
    bodies = np.array([[[3, 3, 0, 0],
                        [3, 9, -1, 0],
                        [7, 8, 4, 4],
                        [8, 8, 4, 0]],
                       [[3, 5, 0, 2],
                        [5, 3, 2, 0],
                        [1, 1, 1, 1],
                        [1, 1, 1, 1]]])
    labels = segments.patch_labels(bodies, 2, robot=np.array([7, 8]))  # 7 and 8: the gripper, one thing
    np.testing.assert_array_equal(labels, [[3, B, 7, 4], [3, B, 1, 1]])  # a tie goes to the lowest id
    with pytest.raises(ValueError, match="multiple of the patch \\(3\\)"):
        segments.patch_labels(bodies, 3, robot=np.array([]))
