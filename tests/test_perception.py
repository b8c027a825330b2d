"""Perception: the silhouette pipeline, optical flow, and the task state from the band peak."""

from __future__ import annotations

import numpy as np
import pytest

from dtxd.perception.image import ImageConfig, ImagePipeline, flow, silhouette
from dtxd.perception.sound import band_peak
from dtxd.perception.task import SoundCalibration, calibrate

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

FS = 48_000


def _scene(x0: int, y0: int = 200) -> np.ndarray:
    """A black frame with a light 200 x 40 px bar at (x0, y0), and a dim drum that never moves."""
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[300:420, 420:560] = (90, 50, 30)  # the drum: part of the background
    frame[y0 : y0 + 40, x0 : x0 + 200] = 230
    return frame


def _background() -> np.ndarray:
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[300:420, 420:560] = (90, 50, 30)
    return frame


def test_silhouette_is_the_bar_and_not_the_background() -> None:
    mask = silhouette(_scene(100), _background(), ImageConfig())
    assert mask.shape == (64, 64) and mask.dtype == np.uint8
    expected = np.zeros((64, 64), np.uint8)
    # The bar scaled by 64/640 (x) and 64/480 (y) covers rows 26.7-32, columns 10-30; partly
    # covered pixels and the blur widen it by one pixel on each side.
    expected[26:33, 9:31] = 1
    assert np.abs(mask.astype(int) - expected).sum() <= 12  # blur and morphology shave the edges
    assert mask[40:56, 42:56].sum() == 0  # the drum is subtracted away


def test_specks_are_opened_away() -> None:
    frame = _background()
    frame[50:54, 50:54] = 255  # 4 px: less than a pixel at 64x64
    assert silhouette(frame, _background(), ImageConfig()).sum() == 0


def test_flow_is_zero_on_a_still_scene_and_follows_the_motion() -> None:
    cfg = ImageConfig()
    a = silhouette(_scene(100), _background(), cfg)
    still = flow(a, a, cfg)
    assert still.shape == (2, 64, 64) and np.abs(still).max() < 1e-3
    b = silhouette(_scene(130), _background(), cfg)  # moved 3 px right at 64x64
    moving = flow(a, b, cfg)
    edge = moving[:, b > 0]
    assert edge[0].mean() > 0.1  # x points right
    assert abs(edge[1].mean()) < 0.5 * edge[0].mean()


def test_the_pipeline_stacks_mask_and_flow_from_consecutive_frames() -> None:
    pipe = ImagePipeline(_background())
    mask, f0 = pipe(_scene(100))
    assert np.abs(f0).max() < 1e-3  # the first frame has nothing to move from
    _, f1 = pipe(_scene(130))
    assert f1[0][mask > 0].mean() > 0.1


def test_bad_frames_and_configs_are_named() -> None:
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        silhouette(np.zeros((480, 640), np.uint8), _background(), ImageConfig())
    with pytest.raises(ValueError, match="odd"):
        ImageConfig(blur=4)


def _tone(freq: float, amp: float = 0.1) -> np.ndarray:
    return amp * np.sin(2 * np.pi * freq * np.arange(FS // 15) / FS)


def test_a_290_hz_tone_is_a_task_state_and_a_200_hz_tone_is_zero() -> None:
    cal = SoundCalibration(v_thre=0.01, v_ref=0.05)
    assert cal.task_state(band_peak(_tone(290.0), FS)) == pytest.approx(0.1 / 0.05, rel=0.16)
    assert cal.task_state(band_peak(_tone(200.0), FS)) == 0.0


def test_calibration_finds_the_noise_floor_and_the_typical_hit() -> None:
    rng = np.random.default_rng(0)
    v = np.abs(rng.normal(0, 0.001, 3000))
    for i in range(100, 3000, 100):  # 29 hits, their peaks around 0.05
        v[i] = rng.uniform(0.04, 0.06)
    cal = calibrate(v)
    assert 0.002 < cal.v_thre < 0.02
    assert cal.v_ref == pytest.approx(0.05, abs=0.005)


def test_calibration_refuses_a_run_without_hits() -> None:
    with pytest.raises(ValueError, match="too few"):
        calibrate(np.abs(np.random.default_rng(0).normal(0, 0.001, 3000)))
