"""Doc pictures: boxes and map cells land where a pinhole projection puts them."""
import numpy as np

from beverse.config import BEVGrid
from viewers.camera_panels import draw_boxes
from viewers.figures import draw_map_points
from viewers.frame import Boxes

# camera 1.5 m above the ego origin looking along +x; optical z -> ego x, optical x -> ego -y, optical y -> ego -z
C2E = np.eye(4, dtype=np.float32)
C2E[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
C2E[:3, 3] = [0, 0, 1.5]
K = np.array([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]], np.float32)


def test_box_wireframe_projects_to_hand_computed_pixels():
    # 2 m cube centred 10 m ahead, 1 m above ground: corners at x = 9/11, y = +-1, z = 0/2
    boxes = Boxes(np.array([[10.0, 0, 1.0]], np.float32), np.full((1, 3), 2.0, np.float32), np.zeros(1, np.float32),
                  np.zeros((1, 2), np.float32), np.zeros(1, np.int64), np.ones(1, np.float32))
    img = draw_boxes(np.zeros((100, 200, 3), np.uint8), boxes, C2E, K, color=(255, 0, 0), thickness=1)
    # near face: x = 9 m, y = +-1 -> u = 100 -+ 100/9; z = 0 -> v = 50 + 1.5*100/9; z = 2 -> v = 50 - 0.5*100/9
    u_left, u_right = round(100 - 100 / 9), round(100 + 100 / 9)
    v_bottom = round(50 + 150 / 9)
    near = lambda v, u: img[v - 1:v + 2, u - 1:u + 2, 0].max() > 100  # noqa: E731 (anti-aliased lines)
    assert near(v_bottom, (u_left + u_right) // 2)  # bottom edge of the near face
    assert near(45, u_left) and near(45, u_right)  # vertical edges
    v, u = np.nonzero(img[..., 0])
    assert abs(u.min() - 100 + 100 / 9) <= 1.5 and abs(v.max() - 50 - 150 / 9) <= 1.5
    assert img[20, 100, 0] == 0 and img[45, 60, 0] == 0  # nothing above or beside the box


def test_map_cells_project_onto_the_ground():
    grid = BEVGrid((0.0, 20.0, 1.0), (-2.0, 2.0, 1.0))
    idx = np.zeros((4, 20), np.int64)
    idx[2, 9] = 1  # cell centre x = 9.5, y = 0.5 -> u = 100 - 50/9.5, v = 50 + 150/9.5
    img = draw_map_points(np.zeros((100, 200, 3), np.uint8), idx, grid, C2E, K)
    v, u = np.nonzero(img.sum(-1))
    assert len(u) == 1 and u[0] == int(100 - 50 / 9.5) and v[0] == int(50 + 150 / 9.5)


def test_the_predict_figure_runs_on_a_whole_forward(tmp_path):
    """`python -m viewers.figures predict` (the README's prediction picture) on sample_data: a 3-frame nano
    forward's depth is [1, S, N, D, fH, fW] and the figure draws the present frame (it used to fail reshaping all
    S frames into one)."""
    import cv2

    from viewers.figures import main

    out = tmp_path / "prediction.png"
    assert main(["predict", "--config", "nano", "--index", "3", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400 and img.std() > 10
