"""The operators and the N panel, registered in real Blender: each works, and refuses clearly."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.bpy


@pytest.fixture()
def addon(blender, tmp_path, monkeypatch):
    import voxel_voyage

    monkeypatch.setenv("VOXEL_VOYAGE_CACHE", str(tmp_path / "cache"))
    voxel_voyage.register()
    try:
        yield blender
    finally:
        voxel_voyage.unregister()


@pytest.fixture(scope="module")
def phantom_files(tmp_path_factory):
    from voxel_voyage.core.io import write_nifti
    from voxel_voyage.core.io.dicom_write import write_dicom_series
    from voxel_voyage.core.phantom import colon_phantom

    root = tmp_path_factory.mktemp("phantom")
    vol, _ = colon_phantom(size=48, seed=1)
    nii = write_nifti(vol, root / "phantom.nii.gz")
    write_dicom_series(vol, root / "dicom", series_description="phantom")
    return {"volume": vol, "nifti": str(nii), "dicom": str(root / "dicom")}


def _import(bpy, path, **kw):
    import os

    if os.path.isdir(path):
        return bpy.ops.voxel_voyage.import_volume(directory=path + "/", **kw)
    return bpy.ops.voxel_voyage.import_volume(filepath=path, **kw)


def test_operators_exist_with_their_idnames(addon):
    for name in ("import_volume", "apply_preset", "window_level", "render_mode", "quality", "render_preview",
                 "clip_box"):
        assert hasattr(addon.ops.voxel_voyage, name), name
    assert "VOXELVOYAGE_PT_main" in dir(addon.types)


def test_volume_operators_refuse_without_a_volume(addon):
    with pytest.raises(RuntimeError, match="Import a study first"):
        addon.ops.voxel_voyage.apply_preset(preset="CT-Bone")
    with pytest.raises(RuntimeError, match="Import a study first"):
        addon.ops.voxel_voyage.render_preview()


def test_import_dicom_places_the_volume_and_builds_the_scene(addon, phantom_files):
    bpy = addon
    assert _import(bpy, phantom_files["dicom"]) == {"FINISHED"}
    from voxel_voyage.addon import volume_object

    obj = bpy.context.view_layer.objects.active
    rec = volume_object.record_of(obj)
    v = phantom_files["volume"]
    assert rec["shape"] == list(v.shape)
    np.testing.assert_allclose(np.array(obj.matrix_world) @ np.r_[0, 0, 0, 1],
                               np.r_[v.index_to_world(np.zeros(3)), 1], atol=1e-6)
    s = bpy.context.scene.voxel_voyage
    assert s.preset == "CT-Bone" and s.last_import_seconds > 0
    assert obj.data.materials[0].node_tree is not None and bpy.context.scene.camera is not None


def test_import_nifti_with_resampling(addon, phantom_files):
    bpy = addon
    assert _import(bpy, phantom_files["nifti"], resample=True, resample_mm=8.0) == {"FINISHED"}
    from voxel_voyage.addon import volume_object

    rec = volume_object.record_of(bpy.context.view_layer.objects.active)
    assert rec["spacing_mm"] == [8.0, 8.0, 8.0]


def test_import_refuses_a_missing_or_bad_input_in_one_line(addon, tmp_path):
    with pytest.raises(RuntimeError) as e:
        _import(addon, str(tmp_path / "nothing-here.nii.gz"))
    msg = str(e.value)
    assert "nothing-here" in msg and "Traceback" not in msg
    bad = tmp_path / "broken.nii.gz"
    bad.write_bytes(b"not a nifti file at all")
    with pytest.raises(RuntimeError) as e:
        _import(addon, str(bad))
    assert "broken.nii.gz" in str(e.value) and "Traceback" not in str(e.value)


def test_preset_window_mode_quality_clip_and_preview(addon, phantom_files):
    bpy = addon
    from voxel_voyage.addon import pipeline, scene_setup

    assert _import(bpy, phantom_files["nifti"]) == {"FINISHED"}
    scene = bpy.context.scene
    s = scene.voxel_voyage
    s.size_px = 32
    assert bpy.ops.voxel_voyage.apply_preset(preset="CT-Lung") == {"FINISHED"}
    assert s.preset == "CT-Lung"
    obj = bpy.context.view_layer.objects.active
    assert obj.data.materials[0]["voxel_voyage_preset"] == "CT-Lung"
    with pytest.raises(RuntimeError, match="no preset named 'CT-Nope'"):
        bpy.ops.voxel_voyage.apply_preset(preset="CT-Nope")

    assert bpy.ops.voxel_voyage.window_level(level=-600, width=900) == {"FINISHED"}
    assert s.use_window and obj.data.materials[0]["voxel_voyage_span_hu"][0] == -1000.0
    assert bpy.ops.voxel_voyage.window_level(reset=True) == {"FINISHED"}
    assert not s.use_window

    assert bpy.ops.voxel_voyage.render_mode(mode="xray", engine="eevee") == {"FINISHED"}
    assert scene.render.engine in ("BLENDER_EEVEE", "BLENDER_EEVEE_NEXT") and s.render_mode == "xray"
    assert bpy.ops.voxel_voyage.render_mode(mode="dvr", engine="cycles") == {"FINISHED"}
    assert scene.render.engine == "CYCLES"

    assert bpy.ops.voxel_voyage.quality(quality="draft") == {"FINISHED"}
    assert scene.cycles.samples == 8 and scene.cycles.volume_step_rate == 2.0
    assert bpy.ops.voxel_voyage.quality(quality="high", samples=3) == {"FINISHED"}
    assert scene.cycles.samples == 3 and scene.cycles.volume_step_rate == 0.5

    assert bpy.ops.voxel_voyage.clip_box(action="ADD", fraction=0.5) == {"FINISHED"}
    assert bpy.data.objects.get(pipeline.CLIP_BOX) is not None
    assert any(n.bl_idname == "ShaderNodeTexCoord" for n in obj.data.materials[0].node_tree.nodes)
    assert bpy.ops.voxel_voyage.clip_box(action="REMOVE") == {"FINISHED"}
    assert not any(n.bl_idname == "ShaderNodeTexCoord" for n in obj.data.materials[0].node_tree.nodes)
    assert bpy.ops.voxel_voyage.clip_box(action="REMOVE") == {"CANCELLED"}  # a warning: nothing to remove

    for mode in ("mip", "minip", "xray", "dvr"):
        assert bpy.ops.voxel_voyage.render_preview(mode=mode, size=24) == {"FINISHED"}
        img = s.preview_image
        assert img is not None and tuple(img.size) == (24, 24) and img["voxel_voyage_mode"] == mode
    assert scene_setup.lights_in(scene) == [] or s.lighting != "OFF"


def test_a_ct_preset_on_values_that_are_not_hu_is_reported_not_refused(addon, phantom_files, tmp_path, capfd):
    bpy = addon
    from voxel_voyage.addon import operators, pipeline, previews
    from voxel_voyage.core.io import write_nifti
    from voxel_voyage.core.volume import Volume

    v = phantom_files["volume"]
    raw = Volume((v.voxels.astype(np.int32) + 1024).astype(np.int16), spacing_mm=v.spacing_mm, modality="OT")
    path = write_nifti(raw, tmp_path / "raw.nii.gz")  # scanner values: air at about 0
    capfd.readouterr()
    assert _import(bpy, str(path)) == {"FINISHED"}
    assert "Warning: the preset" in capfd.readouterr().out  # the import operator's report
    s = bpy.context.scene.voxel_voyage
    assert bpy.ops.voxel_voyage.apply_preset(preset="CT-Bone") == {"FINISHED"}
    assert "Warning: the preset 'CT-Bone' expects HU" in capfd.readouterr().out
    built = operators.rebuild(bpy.context)
    (text,) = built["warnings"]
    assert "'CT-Bone' expects HU" in text and "never reach air" in text
    assert bpy.ops.voxel_voyage.render_preview(mode="dvr", size=16) == {"FINISHED"}
    (shown,) = previews.image_warnings(s.preview_image)
    assert "expects HU" in shown
    assert bpy.ops.voxel_voyage.render_preview(mode="mip", size=16) == {"FINISHED"}
    assert previews.image_warnings(s.preview_image) == []
    # the phantom in HU: no warning anywhere
    assert _import(bpy, phantom_files["nifti"]) == {"FINISHED"}
    assert operators.rebuild(bpy.context)["warnings"] == []
    obj = bpy.context.view_layer.objects.active
    assert pipeline.apply_mode(bpy.context, obj, preset="CT-Bone", mode="xray")["warnings"] == []
    assert bpy.ops.voxel_voyage.render_preview(mode="dvr", size=16) == {"FINISHED"}
    assert previews.image_warnings(s.preview_image) == []


class _Layout:
    """Records what a panel draws; any attribute is a drawing call returning another recorder."""

    def __init__(self, log):
        self.log = log
        self.enabled = True

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.log.append((name, args, kwargs))
            return _Layout(self.log)

        return call


def test_panel_draws_controls_presets_and_time_estimate(addon, phantom_files):
    bpy = addon
    from voxel_voyage.addon import panels

    log = []

    class Fake:
        layout = _Layout(log)

    panels.VOXELVOYAGE_PT_main.draw(Fake(), bpy.context)  # before import: the import button only
    assert any(c[0] == "operator" and c[1][0] == "voxel_voyage.import_volume" for c in log)
    assert _import(bpy, phantom_files["nifti"]) == {"FINISHED"}
    assert bpy.ops.voxel_voyage.render_preview(mode="mip", size=16) == {"FINISHED"}
    for cls in panels.CLASSES:
        assert cls.poll(bpy.context) if hasattr(cls, "poll") else True
        cls.draw(Fake(), bpy.context)
    ops = {c[1][0] for c in log if c[0] == "operator"}
    assert {"voxel_voyage.apply_preset", "voxel_voyage.window_level", "voxel_voyage.render_mode",
            "voxel_voyage.quality", "voxel_voyage.render_preview", "voxel_voyage.clip_box"} <= ops
    props = {c[1][1] for c in log if c[0] == "prop"}
    assert {"preset", "render_mode", "quality", "window_level_hu", "window_width_hu", "engine"} <= props
    labels = [c[2].get("text", "") for c in log if c[0] == "label"]
    assert any(t.startswith("Estimated:") for t in labels)
    assert any(c[0] == "template_icon" for c in log)  # the preview image is shown


def test_import_picks_a_series_and_honours_the_choice(addon, tmp_path):
    from voxel_voyage.addon import operators, volume_object
    from voxel_voyage.core.io import list_series
    from voxel_voyage.core.io.dicom_write import write_dicom_series
    from voxel_voyage.core.phantom import colon_phantom

    big, _ = colon_phantom(size=40, seed=0)
    small, _ = colon_phantom(size=24, seed=0)
    write_dicom_series(big, tmp_path / "study" / "a", series_description="big")
    write_dicom_series(small, tmp_path / "study" / "b", series_description="small")
    folder = str(tmp_path / "study")
    infos = {i.description: i for i in list_series(folder)}
    assert set(infos) == {"big", "small"}
    assert _import(addon, folder) == {"FINISHED"}  # two series: the largest, with an INFO report
    assert volume_object.record_of(addon.context.view_layer.objects.active)["shape"] == list(big.shape)
    assert _import(addon, folder, series=infos["small"].uid) == {"FINISHED"}
    assert volume_object.record_of(addon.context.view_layer.objects.active)["shape"] == list(small.shape)

    class Props:
        filepath = ""
        directory = folder + "/"

    items = operators._series_items(Props(), addon.context)
    assert [i[0] for i in items][0] == "AUTO" and {infos["big"].uid, infos["small"].uid} <= {i[0] for i in items}


def test_preview_job_reports_progress_and_stops_on_cancel(addon, phantom_files):
    from voxel_voyage.addon import previews, volume_object

    assert _import(addon, phantom_files["nifti"]) == {"FINISHED"}
    obj = volume_object.find_volume_object(addon.context)
    job = previews.PreviewJob(obj=obj, mode="dvr", preset="CT-Bone", view="anterior", size=32)
    job.run()
    assert job.error is None and not job.cancelled and job.fraction > 0.5
    img = job.finish(addon.context)
    assert tuple(img.size) == (32, 32)
    job = previews.PreviewJob(obj=obj, mode="dvr", preset="CT-Bone", view="anterior", size=32)
    job.cancel()  # Esc before the first progress report: the render stops at once
    job.run()
    assert job.cancelled and job.result is None
