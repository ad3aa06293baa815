"""The frozen encoder's per-frame features: computed one frame at a time, kept on disk under the encoder's
digest, equal with and without the cache, invalidated when the encoder changes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from priors3d.data.datasets import detection_sample, load_split
from priors3d.nn.enet import ENetEncoder
from priors3d.nn.frame_features import STORED_DTYPE, FrameFeatureCache, encoder_digest, frame_features

SAMPLE = Path(__file__).resolve().parents[2] / "data_small" / "scans"


def _encoder(seed: int) -> ENetEncoder:
    torch.manual_seed(seed)
    return ENetEncoder().eval()


def _frames(count: int = 3) -> torch.Tensor:
    scan = load_split(SAMPLE, "train", limit=1)[0]
    return torch.from_numpy(np.ascontiguousarray(scan.color[:count]))


def test_features_are_each_frame_alone_rounded_to_the_stored_precision():
    encoder, color = _encoder(0), _frames(3)
    feats = frame_features(encoder, color)
    with torch.no_grad():
        batched = encoder.features(encoder.normalize(color))
    assert feats.dtype == torch.float32 and feats.shape == batched.shape
    assert torch.equal(feats, feats.to(STORED_DTYPE).float())  # representable in the stored precision
    torch.testing.assert_close(feats, batched, rtol=2e-3, atol=2e-3)  # only the rounding differs
    assert torch.equal(frame_features(encoder, color[1:2]), feats[1:2])  # a frame's features ignore the others


def test_the_cache_returns_the_computed_features_from_memory_and_from_disk(tmp_path):
    encoder, color = _encoder(0), _frames(3)
    expected = frame_features(encoder, color)
    cache = FrameFeatureCache(tmp_path)
    assert torch.equal(cache.features(encoder, color), expected) and (cache.hits, cache.misses) == (0, 3)
    assert torch.equal(cache.features(encoder, color[[2, 0]]), expected[[2, 0]]) and cache.hits == 2
    files = sorted((tmp_path / encoder_digest(encoder)[:16]).glob("*.npy"))
    assert len(files) == 3 and np.load(files[0]).dtype == np.float16
    fresh = FrameFeatureCache(tmp_path)  # another process: reads the files, computes nothing
    assert torch.equal(fresh.features(encoder, color), expected) and (fresh.hits, fresh.misses) == (3, 0)
    files[0].write_bytes(b"damaged")  # an unreadable file is computed again
    again = FrameFeatureCache(tmp_path, keep_in_memory=False)
    assert torch.equal(again.features(encoder, color), expected) and again.misses == 1


def test_another_encoder_gets_its_own_features(tmp_path):
    color = _frames(2)
    first, second = _encoder(0), _encoder(1)
    assert encoder_digest(first) != encoder_digest(second) == encoder_digest(_encoder(1))
    cache = FrameFeatureCache(tmp_path)
    a, b = cache.features(first, color), cache.features(second, color)
    assert cache.misses == 4 and not torch.allclose(a, b)
    assert torch.equal(b, frame_features(second, color))
    assert len(list(tmp_path.iterdir())) == 2  # one folder per encoder digest


def test_a_detector_back_projects_the_same_volume_with_and_without_the_cache(tmp_path):
    from priors3d.models.sis import SIS3D, SISConfig, anchors_from_boxes
    from priors3d.train.sis import training_box_sizes

    scans = load_split(SAMPLE, "train")
    small, large = anchors_from_boxes(training_box_sizes(scans), float(scans[0].grid.voxel_size), seed=0)
    encoder = _encoder(0)
    model = SIS3D(SISConfig(anchors_small=small, anchors_large=large, voxel_size=float(scans[0].grid.voxel_size),
                            color_channels=encoder.feature_channels), encoder)
    sample = detection_sample(scans[0], num_views=4)
    plain = model.color_volume(sample)
    cache = FrameFeatureCache(tmp_path)
    model.use_feature_cache(cache)
    assert torch.equal(model.color_volume(sample), plain) and cache.misses == 4
    assert torch.equal(model.color_volume(sample), plain) and cache.hits == 4
    assert plain.abs().sum() > 0


def test_the_step_benchmark_reports_every_part_of_a_step(tmp_path, capsys):
    import json

    from priors3d.cli import main

    assert main(["bench", "sis-step", "--data-dir", str(SAMPLE), "--steps", "1", "--variant", "geo+3views",
                 "--json", str(tmp_path / "step.json")]) == 0
    result = json.loads((tmp_path / "step.json").read_text())
    assert set(result["modes"]) == {"geo", "geo, default layout", "geo+3views, features computed",
                                    "geo+3views, features cached", "geo+3views, features cached, default layout"}
    assert result["ratios"]["geo_default_over_channels_last"] == pytest.approx(
        result["modes"]["geo, default layout"]["step"] / result["modes"]["geo"]["step"])
    geo, computed = result["modes"]["geo"], result["modes"]["geo+3views, features computed"]
    assert geo["2D features"] == geo["back-projection"] == 0.0 < computed["2D features"]
    assert all(m["step"] == m["forward"] + m["backward_update"] > 0 for m in result["modes"].values())
    assert "computed / cached" in capsys.readouterr().out
    assert main(["bench", "sis-step", "--data-dir", str(SAMPLE), "--variant", "geo"]) == 2
    assert "variant='geo'" in capsys.readouterr().err


def test_the_main_job_profiles_a_step_into_its_report(tmp_path):
    import priors3d.reproduce as rep
    from priors3d.io import read_json

    step = next(s for s in rep._steps(tmp_path, True, SAMPLE) if s.name == "bench sis-step")
    step.run(False)
    metrics = {"mode": "quick", "environment": {"platform": "p", "cpu_count": 2, "python": "3", "torch": "x",
                                                 "torch_threads": 2, "device": "cpu"},
               "steps": {}, "notebooks": {}, "bench_sis_step": read_json(tmp_path / "bench_sis_step.json")}
    report = rep.render_report(metrics)
    assert "## Where a 3D-SIS training step's time goes" in report
    assert report.count("| geo+5views, features ") == 3 and "| geo | " in report
    assert "Default layout / channels-last per step: geo " in report
