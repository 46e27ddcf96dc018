"""Headless rendering: ``blender -b -P scripts/render.py -- ...`` and ``voxelvoyage blender-render ...``.

Both parse the options of :mod:`voxel_voyage.cli.blender_render` and call
:func:`render_from_args`, which starts from an empty scene, imports the
study (OpenVDB cache reused when fresh), builds the mode with
:func:`pipeline.apply_mode` and renders each frame to PNG.  Returns the
process exit status: 0 when every frame was written.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path

import bpy

from ..core.errors import ValidationError, VoxelVoyageError
from . import pipeline, volume_object

CLASSES = ()


def _frame_path(out: str, frame: int | None) -> str:
    if frame is None:
        return out
    if "#" in out:
        return re.sub(r"#+", lambda m: f"{frame:0{len(m.group(0))}d}", out)
    p = Path(out)
    return str(p.with_name(f"{p.stem}_{frame:04d}{p.suffix or '.png'}"))


def _ensure_registered() -> None:
    if not hasattr(bpy.types.Scene, "voxel_voyage"):
        from .. import register

        register()


def _view_kwargs(view: str) -> dict:
    if "," in view:
        az, el = (float(x) for x in view.split(","))
        return {"view": None, "azimuth_deg": az, "elevation_deg": el}
    return {"view": view}


def render_from_args(args) -> int:
    """Render as the options say; 0 on success, 2 on a refused input (message on stderr)."""
    try:
        return _render(args)
    except VoxelVoyageError as exc:
        print(f"voxelvoyage blender-render: error: {exc}", file=sys.stderr)
        return 2


def _render(args) -> int:
    from ..core.io import list_series, load_volume

    t0 = time.perf_counter()
    if args.size < 8 or args.size > 8192:
        raise ValidationError(f"--size must be 8..8192 pixels, got {args.size}")
    if args.samples is not None and args.samples < 1:
        raise ValidationError(f"--samples must be at least 1, got {args.samples}")
    out = os.path.abspath(args.out)
    if not out.lower().endswith(".png"):
        raise ValidationError("--out must be a .png file", path=out)
    if not os.path.exists(args.input):
        raise ValidationError("input does not exist", path=args.input)
    if args.cache:
        os.environ["VOXEL_VOYAGE_CACHE"] = os.path.abspath(args.cache)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    _ensure_registered()
    context = bpy.context
    frames = list(range(args.frames[0], args.frames[1] + 1)) if args.frames else [None]
    n_time = 1
    if args.frames:
        infos = list_series(args.input)
        n_time = max((i.frames for i in infos if not args.series or i.uid == args.series), default=1)
        if n_time > 1 and args.frames[1] >= n_time:
            raise ValidationError(f"--frames {args.frames[0]}-{args.frames[1]}: the input has {n_time} time points "
                                  f"(0..{n_time - 1})", path=args.input)
    lighting = {"auto": None, "on": True, "off": False}[args.lighting]
    obj = None
    written = []
    report = {"frames": []}
    for frame in frames:
        tf0 = time.perf_counter()
        if obj is None or n_time > 1:
            if obj is not None:
                bpy.data.objects.remove(obj)
            vol = load_volume(args.input, series_uid=args.series, frame=frame if n_time > 1 else None)
            if args.resample:
                vol = vol.resample_isotropic(spacing_mm=args.resample)
            obj, info = volume_object.import_volume(context, vol, scale_m_per_mm=args.scale)
            report["vdb"] = info.path
            report["vdb_rebuilt"] = info.rebuilt
        preset = args.preset or ("MR-Default" if vol.modality.upper() == "MR" else "CT-Bone")
        view = _view_kwargs(args.view)
        if frame is not None and n_time == 1 and len(frames) > 1:
            az0 = view.get("azimuth_deg") or 0.0
            view = {"view": None, "azimuth_deg": az0 + 360.0 * (frame - frames[0]) / len(frames),
                    "elevation_deg": view.get("elevation_deg") or 0.0}
        built = pipeline.apply_mode(context, obj, preset=preset, mode=args.mode, engine=args.engine,
                                    quality=args.quality, samples=args.samples, size=args.size,
                                    lighting=lighting, level=args.level, width=args.width, iso_hu=args.iso,
                                    **view)
        if frame == frames[0]:
            for text in built.get("warnings", ()):
                print(f"voxelvoyage blender-render: warning: {args.input}: {text}", file=sys.stderr)
        scene = context.scene
        path = _frame_path(out, frame)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGB"
        scene.render.image_settings.color_depth = "8"
        tmp = str(Path(path).with_name(f".{Path(path).stem}.{os.getpid()}.tmp.png"))
        scene.render.filepath = tmp
        if frame is not None:
            scene.frame_set(frame)
        bpy.ops.render.render(write_still=True)
        if not os.path.isfile(tmp):
            raise ValidationError("Blender wrote no image", path=path)
        os.replace(tmp, path)
        written.append(path)
        report["frames"].append({"frame": frame, "path": path, "seconds": round(time.perf_counter() - tf0, 3),
                                 "mode": built["plan"].mode, "shader": built["plan"].shader,
                                 "warnings": list(built.get("warnings", ())),
                                 "settings": {k: v for k, v in built["settings"].items()
                                              if isinstance(v, (int, float, str, bool))}})
    if args.save_blend:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.save_blend))
    report["seconds"] = round(time.perf_counter() - t0, 3)
    print(json.dumps(report))
    return 0 if written and all(os.path.isfile(p) for p in written) else 1


def script_main(argv=None) -> int:
    """Entry of scripts/render.py: the options after ``--`` (all of them when there is no ``--``)."""
    import argparse

    from ..cli.blender_render import add_arguments

    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    else:
        argv = argv[1:]
    parser = add_arguments(argparse.ArgumentParser(prog="blender -b -P scripts/render.py --",
                                                   description="Render a CT/MR study with Blender, headless."))
    args = parser.parse_args(argv)
    return render_from_args(args)
