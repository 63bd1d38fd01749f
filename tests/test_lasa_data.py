"""The LASA reader, on the dataset read in place from $TEACH_APP_LASA or ../shared/data/lasa
(skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

from teach_app.bench import _lasa
from teach_app.bench._lasa import DEFAULT_PATH, Demo, downsample, load_shape, single_pattern_shapes

needs_data = pytest.mark.skipif(
    not DEFAULT_PATH.is_dir(),
    reason=f"LASA dataset not found at {DEFAULT_PATH} (it is never copied into the project; "
           "put the .mat files there or set TEACH_APP_LASA=DIR to run these tests)")


def test_default_path_is_the_variable_else_beside_the_repository(tmp_path):
    from teach_app import resources
    assert _lasa.default_path({"TEACH_APP_LASA": str(tmp_path)}) == tmp_path
    beside = _lasa.default_path({"HOME": str(tmp_path)})
    if resources.CHECKOUT is None:                              # an installed wheel
        assert beside == tmp_path / ".local" / "share" / "teach_app" / "lasa"
    else:
        assert beside == resources.CHECKOUT.parent / "shared" / "data" / "lasa"
        assert not beside.is_relative_to(resources.CHECKOUT)    # never inside the project


def test_missing_folder_says_what_to_pass(tmp_path):
    with pytest.raises(FileNotFoundError, match="pass the folder"):
        single_pattern_shapes(tmp_path / "nowhere")


def test_incomplete_folder_is_noticed(tmp_path):
    (tmp_path / "Angle.mat").write_bytes(b"")
    with pytest.raises(ValueError, match="holds 1 single-pattern shapes, expected 26"):
        single_pattern_shapes(tmp_path)


@needs_data
def test_26_single_pattern_shapes():
    names = single_pattern_shapes()
    assert len(names) == 26 and len(set(names)) == 26
    assert not any(n.startswith("Multi_Models") for n in names)
    assert {"Angle", "CShape", "Worm", "heee"} <= set(names)
    assert len(_lasa.shape_names()) == 30


@needs_data
def test_every_shape_has_7_demos_ending_on_the_target():
    for name in single_pattern_shapes():
        demos = load_shape(None, name)
        assert len(demos) == 7, name
        for d in demos:
            assert isinstance(d, Demo)
            assert d.pos.shape == d.vel.shape == d.acc.shape == (1000, 2), name
            assert d.t.shape == (1000,) and d.t[0] == 0.0
            assert d.pos.dtype == np.float64 and np.all(np.isfinite(d.pos))
            np.testing.assert_allclose(np.diff(d.t), d.dt, rtol=1e-6)
            np.testing.assert_allclose(d.pos[-1], 0.0, atol=1e-9)   # the target is (0, 0)
            assert d.data.shape == (1000, 4)


@needs_data
def test_file_velocities_match_the_positions():
    d = load_shape(None, "Sshape")[0]
    # Central differences of the positions agree with the stored velocities (not re-derived).
    fd = np.gradient(d.pos, d.dt, axis=0)
    rel = np.linalg.norm(fd[5:-5] - d.vel[5:-5]) / np.linalg.norm(d.vel[5:-5])
    assert rel < 0.05


@needs_data
def test_downsample_keeps_100_evenly_spaced_samples_with_the_last():
    d = load_shape(None, "Angle")[2]
    s = downsample(d, 100)
    assert s.pos.shape == s.vel.shape == (100, 2) and s.t.shape == (100,)
    np.testing.assert_allclose(s.pos[0], d.pos[0])
    np.testing.assert_allclose(s.pos[-1], d.pos[-1])              # the final sample, on the target
    np.testing.assert_allclose(s.vel[-1], d.vel[-1])
    assert s.t[-1] == pytest.approx(d.t[-1])
    np.testing.assert_allclose(np.diff(s.t), s.dt, rtol=1e-9)
    assert s.dt == pytest.approx(d.t[-1] / 99)
    # Plain [::10] would stop short of the target; the downsample does not.
    assert np.linalg.norm(d.pos[::10][-1]) > 0.01 and np.linalg.norm(s.pos[-1]) < 1e-9
    # Samples are the file's values where times coincide, interpolated in between.
    mid = np.interp(s.t[37], d.t, d.pos[:, 0])
    assert s.pos[37, 0] == pytest.approx(mid)


def test_downsample_on_a_synthetic_demo():
    t = np.arange(11) * 0.1
    pos = np.stack([t, t ** 2], axis=1)
    d = Demo(pos, np.gradient(pos, 0.1, axis=0), np.zeros_like(pos), t, 0.1)
    s = downsample(d, 3)
    np.testing.assert_allclose(s.t, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(s.pos[:, 0], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(s.pos[-1], [1.0, 1.0])
    with pytest.raises(ValueError, match="at least 2"):
        downsample(d, 1)
