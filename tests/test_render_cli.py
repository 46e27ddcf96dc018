"""``voxelvoyage render``: outputs, JSON statistics and one-line refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from _render_helpers import blob_volume
from voxel_voyage.cli import main


@pytest.fixture()
def volume_npz(tmp_path):
    vol = blob_volume(n=(20, 22, 16), spacing=(1.0, 1.0, 1.5))
    path = tmp_path / "blob.npz"
    np.savez(path, voxels=vol.voxels, spacing_mm=np.asarray(vol.spacing_mm), origin_mm=vol.origin_mm,
             direction=vol.direction, modality=np.str_("CT"), units=np.str_("HU"))
    return path


@pytest.mark.parametrize("mode", ["xray", "average", "mip", "minip", "dvr", "iso"])
def test_render_writes_png_npy_and_json(tmp_path, volume_npz, capsys, mode):
    out = tmp_path / f"{mode}.png"
    npy = tmp_path / f"{mode}.npy"
    rc = main(["render", str(volume_npz), "--mode", mode, "--size", "40", "--out", str(out), "--out-npy", str(npy),
               "--json"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    for key in ("seconds", "samples", "samples_skipped", "rays_terminated_early"):
        assert key in stats
    assert stats["samples"] > 0
    img = np.asarray(Image.open(out))
    assert img.shape[:2] == (40, 40)
    arr = np.load(npy)
    assert arr.dtype == np.float32
    assert arr.shape == ((40, 40, 4) if mode in ("dvr", "iso") else (40, 40))
    assert np.all(np.isfinite(arr))


def test_render_options(tmp_path, volume_npz, capsys):
    out = tmp_path / "a.png"
    rc = main(["render", str(volume_npz), "--mode", "dvr", "--preset", "CT-Bone", "--azimuth", "30",
               "--elevation", "15", "--perspective", "--fov", "35", "--size", "32", "--step", "0.75",
               "--no-early-termination", "--no-skipping", "--out", str(out), "--json"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["samples_skipped"] == 0 and stats["rays_terminated_early"] == 0
    assert stats["early_termination"] is None and stats["skipping"] is False
    for view in ("ap", "pa", "lateral", "axial"):
        assert main(["render", str(volume_npz), "--view", view, "--size", "16", "--out", str(out)]) == 0


def test_render_processes_option(tmp_path, volume_npz, capsys):
    from voxel_voyage.core.render.parallel import fork_available

    out = tmp_path / "p.png"
    npy1, npy2 = tmp_path / "one.npy", tmp_path / "two.npy"
    base = ["render", str(volume_npz), "--mode", "dvr", "--azimuth", "20", "--elevation", "10", "--size", "48",
            "--step", "0.5", "--out", str(out), "--json"]
    assert main(base + ["--processes", "1", "--out-npy", str(npy1)]) == 0
    assert json.loads(capsys.readouterr().out)["processes"] == 1
    assert main(base + ["--processes", "2", "--out-npy", str(npy2)]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["processes"] == (2 if fork_available() else 1)
    np.testing.assert_allclose(np.load(npy2), np.load(npy1), atol=2e-6)


@pytest.mark.parametrize("argv,needle", [
    (["--preset", "No-Such-Preset"], "preset"),
    (["--view", "ap", "--azimuth", "10"], "either --view"),
    (["--step", "-1"], "--step"),
    (["--size", "3"], "--size"),
])
def test_render_refusals_are_one_line_exit_2(tmp_path, volume_npz, capsys, argv, needle):
    rc = main(["render", str(volume_npz), "--out", str(tmp_path / "x.png"), *argv])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err


def test_render_refuses_missing_input_and_bad_output_name(tmp_path, volume_npz, capsys):
    assert main(["render", str(tmp_path / "missing.nii"), "--out", str(tmp_path / "x.png")]) == 2
    assert main(["render", str(volume_npz), "--out", str(tmp_path / "x.jpg")]) == 2
    err = capsys.readouterr().err
    assert ".png" in err


def test_render_clip_box_slab_minip(tmp_path):
    """A coronal slab MinIP ignores the air in front of and behind the slab."""
    vox = np.full((24, 30, 20), 40, np.int16)
    vox[:, :5, :] = -1000   # air in front of the body (anterior rows)
    vox[:, 25:, :] = -1000  # air behind it
    vox[10:14, 14:16, 8:12] = -900  # a small gas pocket inside the slab
    path = tmp_path / "slab.npz"
    np.savez(path, voxels=vox, spacing_mm=np.array([1.0, 1.0, 1.0]), origin_mm=np.zeros(3), direction=np.eye(3),
             modality=np.str_("CT"), units=np.str_("HU"))
    npy = tmp_path / "minip.npy"
    rc = main(["render", str(path), "--mode", "minip", "--view", "ap", "--size", "48",
               "--clip-box", "0", "8", "0", "23", "22", "19", "--out", str(tmp_path / "m.png"), "--out-npy", str(npy)])
    assert rc == 0
    img = np.load(npy)
    assert np.all(np.isfinite(img))
    hit = img[img > -1000]  # pixels whose rays miss the box show the background (air)
    assert hit.min() == pytest.approx(-900, abs=1), "the gas pocket is the minimum"
    assert np.median(img) == pytest.approx(40, abs=5), "outside air was clipped away"
    whole = tmp_path / "whole.npy"
    assert main(["render", str(path), "--mode", "minip", "--view", "ap", "--size", "48",
                 "--out", str(tmp_path / "w.png"), "--out-npy", str(whole)]) == 0
    assert np.median(np.load(whole)) < -800, "without the slab, the air in front dominates"
