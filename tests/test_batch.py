"""The batch contract (beverse.batch): collate, to_device, camera geometry, and the import direction of the
training / evaluation layers (they import the batch and data layers, never each other)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from beverse import batch as B
from beverse.data.dataset import collate as dataset_collate

REPO = Path(__file__).resolve().parents[1]


def _item(i: int, invalid: bool = False) -> dict:
    s, n = 3, 6
    return {B.IMGS: torch.full((s, n, 3, 4, 8), float(i)), B.ROTS: torch.eye(3).expand(s, n, 3, 3) * (i + 1),
            B.TRANS: torch.full((s, n, 3), float(i)), B.INTRINS: torch.eye(3).expand(s, n, 3, 3),
            B.POST_ROTS: torch.eye(3).expand(s, n, 3, 3), B.POST_TRANS: torch.zeros(s, n, 3),
            B.FUTURE_EGOMOTIONS: torch.zeros(s + 2, 6), B.IMG_IS_VALID: torch.ones(s + 2, dtype=torch.bool),
            B.GT_BOXES: torch.zeros(i, 9), B.GT_LABELS: torch.zeros(i, dtype=torch.long),
            B.META: {"sample_token": f"t{i}"}, B.HAS_INVALID_FRAME: invalid}


def test_collate_stacks_tensors_and_lists_variable_entries():
    batch = B.collate([_item(1), _item(2, invalid=True)])
    assert batch[B.IMGS].shape == (2, 3, 6, 3, 4, 8) and float(batch[B.IMGS][1].max()) == 2.0
    assert batch[B.HAS_INVALID_FRAME].tolist() == [False, True]
    assert [b.shape[0] for b in batch[B.GT_BOXES]] == [1, 2]  # variable counts stay a list
    assert [m["sample_token"] for m in batch[B.META]] == ["t1", "t2"]
    assert B.SEMANTIC_INDICES not in batch  # absent from the items: absent from the batch
    assert dataset_collate is B.collate  # the data loaders use the same function
    with pytest.raises(ValueError, match="at least one item"):
        B.collate([])


def test_to_device_moves_nested_tensors_and_keeps_the_rest():
    batch = B.collate([_item(1)])
    moved = B.to_device(batch, "meta")
    assert moved[B.IMGS].device.type == "meta" and moved[B.GT_BOXES][0].device.type == "meta"
    assert moved[B.META] == [{"sample_token": "t1"}]
    assert isinstance(B.to_device((torch.zeros(1), 3), "meta"), tuple)


def test_camera_geometry_of_a_batch():
    batch = B.collate([_item(1), _item(2)])
    cams = B.camera_geometry(batch)
    assert torch.equal(cams.rots, batch[B.ROTS]) and torch.equal(cams.post_trans, batch[B.POST_TRANS])
    assert cams.trans.shape == (2, 3, 6, 3) and float(cams.rots[1, 0, 0, 0, 0]) == 3.0


def _imports(path: Path) -> tuple[set[str], list[str]]:
    """(modules imported at module level, function-local import statements)."""
    tree = ast.parse(path.read_text())
    top = {n.module for n in tree.body if isinstance(n, ast.ImportFrom) and n.module}
    top |= {a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    local = [ast.unparse(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
             for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return top, local


@pytest.mark.parametrize("name,other", [("train", "beverse.evaluate"), ("evaluate", "beverse.train")])
def test_train_and_eval_import_downward_only(name, other):
    top, local = _imports(REPO / "beverse" / f"{name}.py")
    assert "beverse.batch" in top and "beverse.data.motion_labels" in top
    assert other not in top
    assert local == []  # no function-local imports (they dodged the train <-> eval cycle)
