"""``voxelvoyage render PATH --mode MODE --out image.png [options]``: render a volume without Blender.

Modes: ``xray`` (DRR, shown as attenuation: air dark, bone bright),
``average``, ``mip``, ``minip`` (grey, windowed by the preset's window or
the 1st..99.5th percentile), ``dvr`` (direct volume rendering with a
preset, RGB over black), ``iso`` (first-hit isosurface, shaded).

Views follow radiological habits (see :mod:`voxel_voyage.core.render.camera`):
``ap`` shows the patient's right on the image left, head up.
``--json`` prints one JSON object: ``seconds``, ``samples``,
``samples_skipped``, ``rays_terminated_early`` and the rest of the render
statistics.  ``--out-npy`` saves the float image (H x W for scalar modes,
H x W x 4 premultiplied RGBA for dvr and iso).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..core.errors import ValidationError

CLI_MODES = ("xray", "average", "mip", "minip", "dvr", "iso")
CLI_VIEWS = ("ap", "pa", "lateral", "axial")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "render",
        help="render a volume to PNG: X-ray, average, MIP, MinIP, DVR or isosurface (pure numpy)",
        description=("Render a volume with the numpy renderer (slice-order shear-warp; the ray caster where "
                     "the view needs it). Errors exit 2 with one line on stderr."),
    )
    p.add_argument("path", metavar="PATH", help="a volume load_volume reads (DICOM folder, NIfTI, NRRD, ...)")
    p.add_argument("--mode", choices=CLI_MODES, default="mip", help="render mode (default mip)")
    p.add_argument("--preset", metavar="NAME", default=None,
                   help="transfer-function preset (dvr default CT-Bone/MR-Default; sets the window of "
                        "mip/minip/average and the iso colour)")
    p.add_argument("--view", choices=CLI_VIEWS, default=None, help="standard view (default ap)")
    p.add_argument("--azimuth", metavar="DEG", type=float, default=None,
                   help="degrees about the patient's S axis from AP towards the patient's left")
    p.add_argument("--elevation", metavar="DEG", type=float, default=None, help="degrees towards the head")
    p.add_argument("--perspective", action="store_true", help="perspective projection")
    p.add_argument("--fov", metavar="DEG", type=float, default=30.0, help="perspective vertical field of view")
    p.add_argument("--size", metavar="PX", type=int, default=512, help="image width and height (default 512)")
    p.add_argument("--step", metavar="MM", type=float, default=None,
                   help="sample distance along rays (default: the smallest voxel spacing)")
    p.add_argument("--iso", metavar="VALUE", type=float, default=None, help="iso mode threshold (HU)")
    p.add_argument("--no-early-termination", action="store_true", help="composite every sample")
    p.add_argument("--no-skipping", action="store_true", help="no empty-space skipping")
    p.add_argument("--engine", choices=("auto", "shearwarp", "raycast"), default="auto",
                   help="traversal (default auto: slice order)")
    p.add_argument("--threads", metavar="N", type=int, default=None,
                   help="worker threads of the slice-order engine (default 1; more measured no faster "
                        "here, use --processes)")
    p.add_argument("--processes", metavar="N", type=int, default=None,
                   help="forked worker processes of the slice-order engine (default: automatic, up to 2 on "
                        "large renders on Linux; 1 renders in this process)")
    p.add_argument("--clip-box", metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"), type=float, nargs=6, default=None,
                   help="render only this box: two opposite corners in LPS mm (e.g. a slab for MinIP)")
    p.add_argument("--out", metavar="PNG", required=True, help="output PNG")
    p.add_argument("--out-npy", metavar="NPY", default=None, help="also save the float image (.npy)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: seconds, samples, samples_skipped, rays_terminated_early, ...")
    return p


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        try:
            return _jsonable(x.item())
        except (ValueError, AttributeError):
            return str(x)
    return x


def run(args) -> int:
    from ..core.io import load_volume
    from ..core.render import render, view_camera
    from ..core.transfer import load_preset

    if args.size < 8 or args.size > 8192:
        raise ValidationError(f"--size must be 8..8192 pixels, got {args.size}")
    if args.view is not None and (args.azimuth is not None or args.elevation is not None):
        raise ValidationError("give either --view or --azimuth/--elevation, not both")
    if args.step is not None and not (math.isfinite(args.step) and args.step > 0):
        raise ValidationError(f"--step must be a positive length in mm, got {args.step}")
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ValidationError("--out must name a .png file", path=out)
    if args.out_npy is not None and Path(args.out_npy).suffix.lower() != ".npy":
        raise ValidationError("--out-npy must name a .npy file", path=args.out_npy)
    vol = load_volume(args.path)
    tf = load_preset(args.preset) if args.preset else None
    if args.azimuth is not None or args.elevation is not None:
        cam = view_camera(vol, view=None, azimuth_deg=args.azimuth or 0.0, elevation_deg=args.elevation or 0.0,
                          perspective=args.perspective, fov_deg=args.fov, size=args.size)
    else:
        cam = view_camera(vol, view=args.view or "ap", perspective=args.perspective, fov_deg=args.fov,
                          size=args.size)
    res = render(vol, camera=cam, mode=args.mode, tf=tf, step_mm=args.step,
                 early_termination=None if args.no_early_termination else 0.99,
                 skipping=not args.no_skipping, iso_value=args.iso, engine=args.engine, threads=args.threads,
                 processes=args.processes,
                 clip_box_mm=None if args.clip_box is None else (args.clip_box[:3], args.clip_box[3:]))
    for text in res.warnings:
        print(f"voxelvoyage render: warning: {args.path}: {text}", file=sys.stderr)
    res.save_png(out)
    if args.out_npy:
        res.save_npy(args.out_npy)
    if args.json:
        st = dict(res.stats)
        keep = {k: st[k] for k in ("seconds", "samples", "samples_skipped", "rays_terminated_early")}
        keep.update({k: v for k, v in st.items() if k not in keep})
        keep["out"] = str(out)
        if args.out_npy:
            keep["out_npy"] = str(args.out_npy)
        keep["image_shape"] = list(res.image.shape)
        keep["warnings"] = list(res.warnings)
        print(json.dumps(_jsonable(keep)))
    return 0
