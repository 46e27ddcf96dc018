"""A CT preset or the X-ray mode on values that are not HU (or MR), and an MR preset on CT, are told
to the user: as ``RenderResult.warnings``, one stderr line each from ``voxelvoyage render``, and
``"warnings"`` in its JSON.  The image is made all the same."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _render_helpers import blob_volume
from voxel_voyage.cli import main
from voxel_voyage.core.render import render, view_camera
from voxel_voyage.core.render.api import HU_AIR_CHECK, value_warnings
from voxel_voyage.core.transfer import load_preset
from voxel_voyage.core.volume import Volume


def _raw_head(units: str = "", modality: str = "OT") -> Volume:
    """Scanner values with air at 0 (like VTK's headsq), not HU."""
    hu = blob_volume(n=(20, 22, 16), spacing=(1.0, 1.0, 1.5), peak=1500.0)
    return Volume((hu.voxels.astype(np.int32) + 1000).astype(np.int16), spacing_mm=hu.spacing_mm,
                  modality=modality, units=units)


def _warn(vol, *, tf=None, mode="dvr"):
    v = vol.voxels
    return value_warnings(vol, tf=None if tf is None else load_preset(tf), mode=mode, vmin=float(v.min()),
                          vmax=float(v.max()))


def test_a_ct_in_hu_draws_no_warning_whether_or_not_it_says_so():
    hu = blob_volume(n=(12, 12, 10))
    assert float(hu.voxels.min()) < HU_AIR_CHECK
    for units in ("HU", ""):
        vol = Volume(hu.voxels, spacing_mm=hu.spacing_mm, modality="CT", units=units)
        for mode, tf in (("dvr", "CT-Bone"), ("dvr", "CT-Colon-Wall"), ("xray", None), ("mip", None)):
            assert _warn(vol, tf=tf, mode=mode) == []
    # a CT that says it is HU is believed even where it holds no air (a crop inside the body)
    crop = Volume(np.full((6, 6, 6), 40, np.int16), spacing_mm=(1.0, 1.0, 1.0), modality="CT", units="HU")
    assert _warn(crop, tf="CT-Bone") == []


def test_values_that_never_reach_air_warn_a_ct_preset_and_the_xray_mode():
    vol = _raw_head()
    (text,) = _warn(vol, tf="CT-Bone")
    assert "CT-Bone" in text and "expects HU" in text and "units not given" in text
    assert f"{float(vol.voxels.min()):g} to {float(vol.voxels.max()):g}" in text
    assert "wrong tissues" in text
    (text,) = _warn(vol, mode="xray")
    assert "X-ray" in text and "attenuation is wrong" in text
    (text,) = _warn(_raw_head(units="raw"), tf="CT-Bone")
    assert "units 'raw'" in text
    # MIP and MinIP only window the values: nothing is classified
    assert _warn(vol, mode="mip") == [] and _warn(vol, mode="minip") == []


def test_presets_of_the_other_modality_warn():
    mr = _raw_head(modality="MR")
    (text,) = _warn(mr, tf="CT-Bone")
    assert "made for CT" in text and "MR" in text
    assert _warn(mr, tf="MR-Default") == []
    ct = blob_volume(n=(12, 12, 10))
    ct = Volume(ct.voxels, spacing_mm=ct.spacing_mm, modality="CT", units="HU")
    (text,) = _warn(ct, tf="MR-Default")
    assert "made for MR" in text and "choose a CT preset" in text


def test_render_carries_the_warnings_and_still_renders():
    vol = _raw_head()
    cam = view_camera(vol, view="ap", size=24)
    res = render(vol, camera=cam, mode="dvr", tf="CT-Bone", processes=1)
    assert len(res.warnings) == 1 and "expects HU" in res.warnings[0]
    assert res.image.shape == (24, 24, 4) and np.all(np.isfinite(res.image))
    assert render(vol, camera=cam, mode="mip", processes=1).warnings == []
    hu = blob_volume(n=(12, 12, 10))
    assert render(hu, camera=view_camera(hu, view="ap", size=16), mode="dvr", processes=1).warnings == []


@pytest.fixture()
def raw_npz(tmp_path):
    vol = _raw_head()
    path = tmp_path / "raw.npz"
    np.savez(path, voxels=vol.voxels, spacing_mm=np.asarray(vol.spacing_mm), origin_mm=vol.origin_mm,
             direction=vol.direction, modality=np.str_("OT"), units=np.str_(""))
    return path


def test_the_command_line_prints_each_warning_and_puts_them_in_its_json(tmp_path, raw_npz, capsys):
    out = tmp_path / "a.png"
    rc = main(["render", str(raw_npz), "--mode", "dvr", "--preset", "CT-Bone", "--size", "24", "--out", str(out),
               "--json"])
    assert rc == 0 and out.is_file()
    cap = capsys.readouterr()
    lines = [ln for ln in cap.err.splitlines() if ln]
    assert len(lines) == 1
    assert lines[0].startswith(f"voxelvoyage render: warning: {raw_npz}: the preset 'CT-Bone' expects HU")
    stats = json.loads(cap.out)
    assert stats["warnings"] == [lines[0].split(f"{raw_npz}: ", 1)[1]]
    rc = main(["render", str(raw_npz), "--mode", "mip", "--size", "24", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0 and cap.err == "" and json.loads(cap.out)["warnings"] == []
