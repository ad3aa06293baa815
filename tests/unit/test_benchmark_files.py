"""Bad inputs of the ScanNet benchmark files are named; scenes without predictions; a light import."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from priors3d.cli import main
from priors3d.eval import (
    BenchmarkFileError,
    Instances,
    evaluate_folders,
    evaluate_instances,
    ground_truth_ids,
    read_ground_truth,
    write_ground_truth,
    write_predictions,
)
from priors3d.eval.benchmark_files import MissingPredictionsWarning
from test_eval_instances import masks_of  # the tests' one helper for masks (pytest puts tests/unit on the path)


def test_import_priors3d_eval_loads_neither_open3d_nor_trimesh():
    code = "import priors3d.eval, sys; print('open3d' in sys.modules, 'trimesh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_official_gt_order_through_the_files(tmp_path):
    # the 0.25 case of test_eval_instances, written and read back: A takes p1 (listed first), B takes p2
    gt = Instances([3, 3], masks_of(8, range(0, 4), range(4, 8)))
    pred = Instances([3, 3], masks_of(8, [0, 1, 2, 4, 5, 6, 7], range(4, 8)), scores=[0.9, 0.5])
    write_predictions(tmp_path / "pred", "scene", pred)
    write_ground_truth(tmp_path / "gt", "scene", ground_truth_ids(gt))
    table = evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3], iou_thresholds=(0.25, 0.5))
    np.testing.assert_allclose(table.ap, [[1.0, 0.5]])


def test_gt_with_raw_class_ids_is_named(tmp_path):
    write_ground_truth(tmp_path / "gt", "scene", np.array([0, 5, 5, 7, 0, 3]))
    with pytest.raises(BenchmarkFileError) as info:
        read_ground_truth(tmp_path / "gt", "scene", [3, 5, 7])
    message = str(info.value)
    assert str(tmp_path / "gt" / "scene.txt") in message
    assert "values seen: 3, 5, 7" in message and "label_id * 1000 + instance_id" in message
    # the same through the folders and the CLI (one error line, exit code 2)
    write_predictions(tmp_path / "pred", "scene", Instances([5], masks_of(6, [1, 2]), scores=[0.9]))
    with pytest.raises(BenchmarkFileError, match="every non-zero value is below 1000"):
        evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3, 5, 7])
    many = np.arange(0, 40)
    write_ground_truth(tmp_path / "gt", "many", many)
    with pytest.raises(BenchmarkFileError, match=r"values seen: 1, 2, .*, 10, \.\.\. \(39 distinct\)"):
        read_ground_truth(tmp_path / "gt", "many", [3])
    # all zeros (nothing annotated) and groups next to proper ids stay valid
    write_ground_truth(tmp_path / "gt", "empty", np.zeros(4, dtype=np.int64))
    assert len(read_ground_truth(tmp_path / "gt", "empty", [3])[0]) == 0
    write_ground_truth(tmp_path / "gt", "mixed", np.array([3001, 3001, 7, 0]))
    inst, void = read_ground_truth(tmp_path / "gt", "mixed", [3])
    assert inst.classes.tolist() == [3] and void.tolist() == [False, False, True, True]


def write_two_scenes(tmp_path):
    """scene_a: both instances predicted; scene_b: GT only (no prediction file)."""
    gt = Instances([3, 3], masks_of(6, [0, 1], [3, 4]))
    pred = Instances([3, 3], masks_of(6, [0, 1], [3, 4]), scores=[0.9, 0.8])
    write_predictions(tmp_path / "pred", "scene_a", pred)
    write_ground_truth(tmp_path / "gt", "scene_a", ground_truth_ids(gt))
    write_ground_truth(tmp_path / "gt", "scene_b", ground_truth_ids(gt))
    return pred, gt


def test_gt_scenes_without_predictions_warn_and_follow_the_official_script(tmp_path):
    pred, gt = write_two_scenes(tmp_path)
    with pytest.warns(MissingPredictionsWarning) as record:
        table = evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3])
    assert len(record) == 1
    message = str(record[0].message)
    assert "scene_b" in message and "scene_a" not in message and "\n" not in message
    # the official script lists the prediction folder: scene_b is not evaluated
    assert table.num_gt.tolist() == [2] and table.ap.tolist() == [[1.0, 1.0]]
    # missing="count": its two instances are missed -> recall 1/2 at precision 1: AP 1/2
    with pytest.warns(MissingPredictionsWarning, match="counted as missed"):
        counted = evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3], missing="count")
    assert counted.num_gt.tolist() == [4] and counted.ap.tolist() == [[0.5, 0.5]]
    empty = Instances(np.zeros(0, dtype=np.int64), np.zeros((0, 6), dtype=bool), scores=np.zeros(0))
    direct = evaluate_instances([pred, empty], [gt, gt], [3])
    np.testing.assert_array_equal(counted.ap, direct.ap)
    with pytest.raises(ValueError, match="missing='ignore'"):
        evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3], missing="ignore")
    # every scene predicted: no warning
    write_predictions(tmp_path / "pred", "scene_b", pred)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3])


def test_cli_prints_one_warning_line_for_scenes_without_predictions(tmp_path, capsys):
    write_two_scenes(tmp_path)
    assert main(["eval-instances", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: 1 GT scene(s)") and "scene_b" in lines[0]
    assert "| display" in captured.out


def test_many_missing_scenes_are_listed_on_one_line(tmp_path):
    write_two_scenes(tmp_path)
    for i in range(12):
        write_ground_truth(tmp_path / "gt", f"extra{i:02d}", np.array([3001, 0, 0, 0, 0, 0]))
    with pytest.warns(MissingPredictionsWarning, match=r"13 GT scene\(s\) .*extra00, .*\.\.\. \(13 in all\)"):
        evaluate_folders(tmp_path / "pred", tmp_path / "gt", [3])


@pytest.mark.parametrize("which", ["listing", "mask", "gt"])
def test_binary_files_are_named(tmp_path, which):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    write_predictions(pred_dir, "scene", Instances([3], masks_of(4, [0, 1]), scores=[0.9]))
    write_ground_truth(gt_dir, "scene", np.array([3001, 3001, 0, 0]))
    target = {"listing": pred_dir / "scene.txt", "mask": pred_dir / "predicted_masks" / "scene_000.txt",
              "gt": gt_dir / "scene.txt"}[which]
    target.write_bytes(np.arange(4, dtype=np.float32).tobytes() + b"\x89PNG\xff")  # a saved array, not text
    with pytest.raises(BenchmarkFileError) as info:
        evaluate_folders(pred_dir, gt_dir, [3])
    assert str(info.value).startswith(f"{target}: not a text file")
    # invalid UTF-8 without NUL bytes is named as well
    target.write_bytes(b"\xff\xfe3 5\n")
    with pytest.raises(BenchmarkFileError, match="not a text file"):
        evaluate_folders(pred_dir, gt_dir, [3])
