"""What accuracy costs in time, and speed against VTK's CPU ray caster.

Run with the project environment (it starts the VTK side in the bench
environment, ``.venv-bench``, which has VTK and matplotlib; VTK is never a
runtime or test dependency)::

    .venv/bin/python bench/render.py            # full: 512x512x400 colon phantom + chest CT, 512^2
    .venv/bin/python bench/render.py --quick    # 256-class phantom, 256^2, fewer steps
    .venv/bin/python bench/render.py --no-accuracy --no-chest   # only the speed targets on the phantom

Prints three tables (Markdown) and writes ``out/bench/render.json`` and
plots ``docs/img/render_*.png``:

1. Targets: axis-aligned MIP vs one ``np.max`` pass; oblique MIP at 0.5 mm,
   composite and shaded composite DVR vs ``vtkFixedPointVolumeRayCastMapper``
   (2 threads, auto-adjust off, same view, image size and sample
   distance): time ratio (best of N wall-clock runs, CPU time too, the worker
   processes' included as they report it) and image difference; ours renders with its default, two forked
   processes on this machine (``--processes``: slabs for MIP and MinIP, runs
   of slabs or row bands for compositing), and is also timed in one process in the same run; early termination + skipping sample reduction
   with CT-Colon-Wall.  Both sides are timed on repeated renders of the same view (VTK keeps
   its gradient and normal tables, ours the view's plan, slab tile counts and warp: see
   ``shearwarp.view_plan``); the first render of each is reported beside them.
2. Step size vs RMS error against a fine-step reference (the ray caster at
   1/8 mm with exact path coverage) vs time, per mode, with and without
   early termination and skipping.
3. The same speed rows on the real chest CT.

The machine is shared and its speed drifts within seconds: against VTK, ours and VTK's renders
alternate one by one (at least 5 pairs, VTK's worker kept running between them), the ratio is
best against best, and ``ratio_pairs_median`` / ``ratio_pairs_range`` give ours / VTK's over the
adjacent pairs; other timings are the best of ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
from voxel_voyage.core.render import render, view_camera
from voxel_voyage.core.render.shearwarp import clear_view_cache
from voxel_voyage.core.transfer import load_preset
from voxel_voyage.core.volume import Volume

BENCH_PY = REPO / ".venv-bench" / "bin" / "python"
CACHE = REPO / "out" / "bench_cache"
OUT = REPO / "out" / "bench"


# ----------------------------------------------------------------------------- data
def colon_volume(size: int) -> Volume:
    CACHE.mkdir(parents=True, exist_ok=True)
    npy = CACHE / f"colon{size}.npy"
    meta = CACHE / f"colon{size}.json"
    if not (npy.exists() and meta.exists()):
        from voxel_voyage.core.phantom import colon_phantom

        print(f"generating the colon phantom at size {size} (cached in {npy}) ...", flush=True)
        vol, _ = colon_phantom(size=size, seed=0)
        tmp = npy.with_suffix(".tmp.npy")
        np.save(tmp, np.ascontiguousarray(vol.voxels))
        os.replace(tmp, npy)
        meta.write_text(json.dumps({"spacing_mm": list(vol.spacing_mm), "origin_mm": vol.origin_mm.tolist(),
                                    "direction": vol.direction.tolist()}))
    m = json.loads(meta.read_text())
    return Volume(np.load(npy), spacing_mm=m["spacing_mm"], origin_mm=m["origin_mm"], direction=m["direction"],
                  modality="CT", units="HU", metadata={"path": str(npy)})


def chest_volume():
    path = REPO.parent / "shared" / "data" / "chest-ct-dicom"
    if not path.is_dir():
        return None
    from voxel_voyage.core.io import load_volume
    from voxel_voyage.core.display import reorient_to_lps

    vol = reorient_to_lps(load_volume(path))
    CACHE.mkdir(parents=True, exist_ok=True)
    npy = CACHE / "chest.npy"
    if not npy.exists():
        np.save(npy, np.ascontiguousarray(vol.voxels))
    vol.metadata["path"] = str(npy)
    return vol


# ----------------------------------------------------------------------------- VTK side
def vtk_available() -> bool:
    if not BENCH_PY.exists():
        return False
    r = subprocess.run([str(BENCH_PY), "-c", "import vtk"], capture_output=True)
    return r.returncode == 0


def vtk_render(vol: Volume, cam, *, blend: str, tf, shade: bool, step_mm: float, repeats: int,
               threads: int = 2, interleave=None) -> dict:
    """VTK's first render and ``repeats`` more, in a worker process.

    ``interleave``: a function rendering ours once and returning ``(seconds, cpu_seconds)``; it is
    then called ``repeats`` times between VTK's single renders (ours first in every other pair), and
    the result also holds ``ours_seconds``, ``ours_cpu_seconds`` and ``pair_ratios`` (ours / VTK per
    pair): the machine's speed drifts by up to 1.5x within minutes, and renders next to each other
    see the same drift.
    """
    npy = vol.metadata["path"]
    with tempfile.TemporaryDirectory(prefix="vvbench-") as tmp:
        out = Path(tmp) / "img.npy"
        job = {"volume_npy": npy, "spacing_mm": list(vol.spacing_mm), "origin_mm": vol.origin_mm.tolist(),
               "blend": blend, "sample_distance_mm": step_mm, "threads": int(threads), "image_size": list(cam.image_size),
               "camera": {"position_mm": list(cam.position_mm), "look_at_mm": list(cam.look_at_mm),
                          "up": cam.up_vector.tolist(), "parallel_scale_mm": cam.width_mm * cam.image_size[1]
                          / cam.image_size[0] / 2.0},
               "scalar_opacity": tf.opacity_points.tolist(), "color": tf.color_points.tolist(),
               "gradient_opacity": None, "shade": bool(shade), "ambient": tf.shading.ambient,
               "diffuse": tf.shading.diffuse, "specular": tf.shading.specular,
               "specular_power": tf.shading.specular_power, "repeats": repeats, "out_npy": str(out)}
        t0 = time.perf_counter()
        if interleave is None:
            r = subprocess.run([str(BENCH_PY), str(REPO / "bench" / "_vtk_worker.py")], input=json.dumps(job),
                               capture_output=True, text=True)
            lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
            if r.returncode != 0 or not lines:
                raise RuntimeError(f"VTK worker failed: {r.stderr[-1500:]}")
            res = json.loads(lines[-1])
        else:
            res = _vtk_interleaved(job, interleave, repeats)
        res["image"] = np.load(out)
        res["wall_total"] = time.perf_counter() - t0
        res["best_seconds"] = min(res["all_seconds"]) if res["all_seconds"] else res["seconds"]
        if res.get("all_cpu_seconds"):
            res["best_cpu_seconds"] = res["all_cpu_seconds"][int(np.argmin(res["all_seconds"]))]
        return res


def _vtk_interleaved(job: dict, ours, pairs: int) -> dict:
    """Run the VTK worker in its interleaved protocol (see bench/_vtk_worker.py) against ``ours``."""
    job = dict(job, interleaved=True)
    with tempfile.TemporaryFile(mode="w+") as err:
        proc = subprocess.Popen([str(BENCH_PY), str(REPO / "bench" / "_vtk_worker.py")], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1)

        def reply() -> dict:
            for line in proc.stdout:
                if line.startswith("{"):
                    return json.loads(line)
            proc.wait()
            err.seek(0)
            raise RuntimeError(f"VTK worker failed (exit {proc.returncode}): {err.read()[-1500:]}")

        try:
            proc.stdin.write(json.dumps(job) + "\n")
            reply()  # ready: its first render is done
            ours_s, ours_cpu, vtk_s = [], [], []
            for i in range(int(pairs)):
                if i % 2 == 0:
                    t, c = ours()
                proc.stdin.write("render\n")
                vtk_s.append(reply()["seconds"])
                if i % 2 == 1:
                    t, c = ours()
                ours_s.append(t)
                ours_cpu.append(c)
            proc.stdin.write("done\n")
            proc.stdin.close()
            res = reply()
            if proc.wait() != 0:
                raise RuntimeError(f"VTK worker exited with {proc.returncode}")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    res.update(ours_seconds=ours_s, ours_cpu_seconds=ours_cpu,
               pair_ratios=[a / b for a, b in zip(ours_s, vtk_s)])
    return res


# ----------------------------------------------------------------------------- helpers
def _cpu_seconds() -> float:
    """CPU time of this process (its threads included)."""
    return time.process_time()


def best_of(fn, repeats: int):
    """(last value, best wall seconds, CPU seconds of that run).  The CPU time is this process's plus,
    for a render, what its worker processes spent on it (``stats["worker_cpu_seconds"]``, reported by
    the workers themselves: kept workers are never reaped, so children times would miss them)."""
    best = None
    out = None
    cpu_best = None
    for _ in range(repeats):
        c0 = _cpu_seconds()
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        dc = _cpu_seconds() - c0
        stats = getattr(out, "stats", None)
        if isinstance(stats, dict):
            dc += float(stats.get("worker_cpu_seconds", 0.0))
        if best is None or dt < best:
            best, cpu_best = dt, dc
    return out, best, cpu_best


def display_rgb(res, tf=None) -> np.ndarray:
    """Our result as VTK shows it: RGB in [0, 1] over black (MIP/MinIP/average through the TF)."""
    img = res.image
    if img.ndim == 3:
        return np.clip(img[..., :3], 0, 1)
    rgb = tf.color(img).astype(np.float32)
    a = tf.opacity(img).astype(np.float32)
    out = rgb * a[..., None]
    cov = res.extras.get("coverage")
    if cov is not None:
        out *= cov[..., None]
    return np.clip(out, 0, 1)


def rms(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def scalar_scale(img) -> float:
    lo, hi = np.percentile(img, [1, 99])
    return max(float(hi - lo), 1e-6)


def md_table(rows, cols) -> str:
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- 1. targets
def targets(vol: Volume, *, size: int, repeats: int, use_vtk: bool, label: str, threads: int = 1,
            processes: int | None = None, compare_threads: int | None = None, compare_one_process: bool = True,
            vtk_one_thread: bool = False) -> list:
    rows = []
    obl = dict(view=None, azimuth_deg=30, elevation_deg=20)
    cam_ap = view_camera(vol, view="ap", size=size)
    cam_obl = view_camera(vol, size=size, **obl)
    # axis-aligned MIP against one pass of np.max over the voxels: both take tens of milliseconds, so
    # they alternate, more often than the long cases (the machine's speed drifts within seconds)
    t_np = t = c = None
    for _ in range(max(repeats, 7)):
        _, tn, _ = best_of(lambda: vol.voxels.max(axis=1), 1)
        res, tr, cr = best_of(lambda: render(vol, camera=cam_ap, mode="mip"), 1)
        t_np = tn if t_np is None else min(t_np, tn)
        if t is None or tr < t:
            t, c = tr, cr
    rows.append({"volume": label, "case": "axis-aligned MIP (AP)", "ours_s": f"{t:.3f}", "ours_cpu_s": f"{c:.3f}",
                 "reference": "np.max(axis=1)", "ref_s": f"{t_np:.3f}", "ratio": f"{t / t_np:.2f}",
                 "target": "<= 2.0", "met": t / t_np <= 2.0, "samples": res.stats["samples"]})
    cases = [
        ("oblique MIP 0.5 mm", dict(mode="mip", step_mm=0.5), "mip", "CT-MIP", False, 0.5),
        ("oblique composite DVR 0.5 mm (CT-Bone)", dict(mode="dvr", tf="CT-Bone", step_mm=0.5, shading=None),
         "composite", "CT-Bone", False, 1.0),
        ("oblique shaded DVR 0.5 mm (CT-Bone)", dict(mode="dvr", tf="CT-Bone", step_mm=0.5, shading="post"),
         "composite", "CT-Bone", True, 1.0),
        ("AP CT-Colon-Wall 0.5 mm (shaded)", dict(mode="dvr", tf="CT-Colon-Wall", step_mm=0.5), "composite",
         "CT-Colon-Wall", True, None),
        ("oblique MinIP 0.5 mm", dict(mode="minip", step_mm=0.5), "minip", "CT-MIP", False, None),
    ]
    for name, kw, blend, tfname, shade, target in cases:
        cam = cam_ap if name.startswith("AP") else cam_obl
        tf = load_preset(tfname)

        def ours_once():
            return best_of(lambda: render(vol, camera=cam, threads=threads, processes=processes, **kw), 1)

        # a first render of the view (its plan, slab tile counts and warp made afresh), like VTK's first
        clear_view_cache()
        res, t_first, _ = ours_once()
        v = None
        if use_vtk:
            # ours and VTK's renders alternate, one each, so that both see the same moments of the machine
            v = vtk_render(vol, cam, blend=blend, tf=tf, shade=shade, step_mm=kw["step_mm"], repeats=max(repeats, 5),
                           interleave=lambda: ours_once()[1:])
            best = int(np.argmin(v["ours_seconds"]))
            t, c = v["ours_seconds"][best], v["ours_cpu_seconds"][best]
        else:
            res, t, c = best_of(lambda: render(vol, camera=cam, threads=threads, processes=processes, **kw), repeats)
        row = {"volume": label, "case": name, "ours_s": f"{t:.3f}", "ours_cpu_s": f"{c:.3f}", "threads": threads,
               "processes": res.stats.get("processes", 1),
               "samples": res.stats["samples"], "samples_skipped": res.stats["samples_skipped"],
               "rays_terminated_early": res.stats["rays_terminated_early"]}
        row["ours_first_s"] = f"{t_first:.3f}"
        if compare_one_process and res.stats.get("processes", 1) > 1:
            # the same render in one process, in the same run: what the forked bands buy on this machine
            _, t_one, _ = best_of(lambda: render(vol, camera=cam, threads=threads, processes=1, **kw), repeats)
            row["ours_1_process_s"] = f"{t_one:.3f}"
        if compare_threads and compare_threads != threads:
            # the same render on more row bands, in the same run: what threads buy on this machine
            _, t_more, _ = best_of(lambda: render(vol, camera=cam, threads=compare_threads, processes=1, **kw),
                                   repeats)
            row[f"ours_{compare_threads}_threads_s"] = f"{t_more:.3f}"
        if use_vtk:
            vt = v["best_seconds"]
            ours_rgb = display_rgb(res, tf)
            vtk_rgb = v["image"].astype(np.float32) / 255.0
            vc = v.get("best_cpu_seconds")
            row.update({"reference": "VTK fixed-point (2 threads)", "ref_s": f"{vt:.3f}",
                        "ref_cpu_s": "" if vc is None else f"{vc:.3f}",
                        "cpu_ratio": "" if not vc else f"{c / vc:.2f}",
                        "ref_first_s": f"{v['first_seconds']:.3f}", "ratio": f"{t / vt:.2f}",
                        "ratio_pairs_median": f"{float(np.median(v['pair_ratios'])):.2f}",
                        "ratio_pairs_range": f"{min(v['pair_ratios']):.2f}-{max(v['pair_ratios']):.2f}",
                        "image_rms_vs_vtk": f"{rms(ours_rgb, vtk_rgb):.4f}",
                        "image_mean_abs_vs_vtk": f"{float(np.mean(np.abs(ours_rgb - vtk_rgb))):.4f}"})
            if vtk_one_thread:
                v1 = vtk_render(vol, cam, blend=blend, tf=tf, shade=shade, step_mm=kw["step_mm"], repeats=repeats,
                                threads=1)
                row["ref_1_thread_s"] = f"{v1['best_seconds']:.3f}"
                row["ratio_vs_1_thread"] = f"{t / v1['best_seconds']:.2f}"
            if target is not None:
                row["target"] = f"<= {target}"
                row["met"] = t / vt <= target
        rows.append(row)
        print(f"  {label}: {name}: ours {t:.3f}s " + (f"VTK {row.get('ref_s')}s ratio {row.get('ratio')}"
                                                     if use_vtk else ""), flush=True)
    # sample reduction with CT-Colon-Wall
    kw = dict(mode="dvr", tf="CT-Colon-Wall", step_mm=0.5)
    fast, t_fast, _ = best_of(lambda: render(vol, camera=cam_ap, **kw), 1)
    brute, t_brute, _ = best_of(lambda: render(vol, camera=cam_ap, early_termination=None, skipping=False, **kw), 1)
    red = brute.stats["samples"] / max(fast.stats["samples"], 1)
    rows.append({"volume": label, "case": "CT-Colon-Wall: ET+skipping vs brute force (samples)",
                 "ours_s": f"{t_fast:.3f}", "ref_s": f"{t_brute:.3f}", "reference": "brute force",
                 "ratio": f"{1 / red:.3f}", "samples": fast.stats["samples"],
                 "samples_brute_force": brute.stats["samples"], "reduction": f"{red:.1f}x", "target": ">= 3x fewer",
                 "met": red >= 3.0, "max_pixel_change": f"{float(np.abs(fast.image - brute.image).max()):.4f}"})
    return rows


# ----------------------------------------------------------------------------- 2. accuracy vs step
def accuracy(vol: Volume, *, size: int, steps, ref_step: float, label: str) -> list:
    """Step vs RMS error vs time on an oblique view.

    ``rms_error``: against the ray caster at ``ref_step`` (exact path coverage), i.e. everything a
    render gets wrong.  ``rms_vs_own_fine``: against the same engine and settings at ``ref_step``,
    i.e. the part that comes from the step alone (slice order adds a step-independent term from
    its intermediate grid and final warp, which ``intermediate_scale`` 0.5 shrinks).
    Scalar images are divided by the reference's 1st..99th percentile range; RGBA is in [0, 1].
    """
    cam = view_camera(vol, size=size, view=None, azimuth_deg=30, elevation_deg=20)
    # MinIP through a slab inside the body (through the whole box every ray meets outside air)
    c = vol.index_to_patient((np.asarray(vol.shape) - 1) / 2.0)
    ext = np.asarray(vol.extent_mm)
    slab = (tuple(c - ext * np.array([0.35, 0.15, 0.45])), tuple(c + ext * np.array([0.35, 0.15, 0.45])))
    modes = [("xray", {}), ("mip", {}), ("minip", dict(mode="minip", clip_box_mm=slab)), ("average", {}),
             ("dvr CT-Bone", dict(mode="dvr", tf="CT-Bone", shading=None)),
             ("dvr CT-Bone shaded", dict(mode="dvr", tf="CT-Bone", shading="post")),
             ("dvr CT-Colon-Wall", dict(mode="dvr", tf="CT-Colon-Wall"))]
    configs = [("shearwarp", None, True), ("shearwarp", None, False), ("shearwarp", 0.5, True),
               ("raycast", None, True)]
    rows = []
    for name, kw in modes:
        kw = dict(kw) if kw else {"mode": name}
        mode = kw.pop("mode")
        t0 = time.perf_counter()
        ref = render(vol, camera=cam, mode=mode, engine="raycast", step_mm=ref_step, early_termination=0.999, **kw)
        t_ref = time.perf_counter() - t0
        scale = 1.0 if ref.image.ndim == 3 else scalar_scale(ref.image)
        print(f"  {label}: reference {name} at {ref_step} mm: {t_ref:.1f}s", flush=True)
        own = {}
        for engine, isc, accel in configs:
            if engine == "raycast":
                continue
            key = (isc,)
            if key not in own:
                own[key] = render(vol, camera=cam, mode=mode, engine=engine, step_mm=ref_step,
                                  early_termination=0.999, intermediate_scale=isc, **kw).image
        for step in steps:
            for engine, isc, accel in configs:
                if not accel and mode not in ("dvr", "iso", "mip", "minip"):
                    continue
                if engine == "raycast" and step < 1.0:
                    continue
                c0 = time.perf_counter()
                r = render(vol, camera=cam, mode=mode, engine=engine, step_mm=step, intermediate_scale=isc,
                           early_termination=0.99 if accel else None, skipping=accel, **kw)
                dt = time.perf_counter() - c0
                own_fine = ref.image if engine == "raycast" else own[(isc,)]
                rows.append({"volume": label, "mode": name,
                             "engine": engine + ("" if isc is None else f" x{isc}"), "step_mm": step,
                             "accel": accel, "seconds": round(dt, 3), "samples": r.stats["samples"],
                             "rms_error": rms(r.image, ref.image) / scale,
                             "rms_vs_own_fine": rms(r.image, own_fine) / scale})
        print(f"  {label}: {name} done", flush=True)
    return rows


# ----------------------------------------------------------------------------- plots
PLOT_SCRIPT = r'''
import json, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
data = json.load(open(sys.argv[1]))
out = sys.argv[2]
rows = data["accuracy"]
modes = []
for r in rows:
    if r["mode"] not in modes:
        modes.append(r["mode"])
styles = (("shearwarp", True, "-", "slice order", "tab:blue"),
          ("shearwarp", False, "--", "slice order, no termination/skipping", "tab:cyan"),
          ("shearwarp x0.5", True, "-.", "slice order, intermediate x0.5", "tab:orange"),
          ("raycast", True, ":", "ray caster", "tab:green"))
if modes:
    ncol = 4
    nrow = (len(modes) + ncol - 1) // ncol
    fig, axes = plt.subplots(2 * nrow, ncol, figsize=(15, 6.2 * nrow), squeeze=False)
    for n, m in enumerate(modes):
        ax = axes[2 * (n // ncol)][n % ncol]
        ax2 = axes[2 * (n // ncol) + 1][n % ncol]
        for eng, accel, ls, lab, col in styles:
            pts = sorted((r["step_mm"], r["rms_error"], r["seconds"], r["rms_vs_own_fine"]) for r in rows
                         if r["mode"] == m and r["engine"] == eng and r["accel"] == accel)
            if len(pts) < 2:
                continue
            ax.loglog([p[0] for p in pts], [max(p[1], 1e-6) for p in pts], ls, marker="o", label=lab, color=col)
            if eng != "raycast":
                ax.loglog([p[0] for p in pts], [max(p[3], 1e-6) for p in pts], ls, marker="x", alpha=0.45,
                          color=col)
            ax2.loglog([p[2] for p in pts], [max(p[1], 1e-6) for p in pts], ls, marker="o", color=col)
            for p in pts:
                ax2.annotate(f"{p[0]:g}", (p[2], max(p[1], 1e-6)), fontsize=6)
        ax.set_title(m, fontsize=9)
        steps = sorted({r["step_mm"] for r in rows})
        ax.set_xticks(steps)
        ax.set_xticklabels([f"{x:g}" for x in steps])
        ax.minorticks_off()
        ax.set_xlabel("step (mm)", fontsize=8)
        ax.set_ylabel("RMS error", fontsize=8)
        ax2.set_xlabel("seconds (labels: step mm)", fontsize=8)
        ax2.set_ylabel("RMS error", fontsize=8)
        for a in (ax, ax2):
            a.grid(True, which="both", alpha=0.3)
            a.tick_params(labelsize=7)
        if n == 0:
            ax.legend(fontsize=6)
    for n in range(len(modes), nrow * ncol):
        axes[2 * (n // ncol)][n % ncol].axis("off")
        axes[2 * (n // ncol) + 1][n % ncol].axis("off")
    fig.suptitle("oblique view of the colon phantom: RMS error against the ray caster at 1/8 mm (o), "
                 "and against the same engine at 1/8 mm (x, the step's share); scalar images / 1-99 % range",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out + "/render_accuracy.png", dpi=100)
t = [r for r in data["targets"] if str(r.get("reference", "")).startswith("VTK")]
if t:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    names = [f"{r['volume']}: {r['case']}" for r in t]
    ours = [float(r["ours_s"]) for r in t]
    vtk = [float(r["ref_s"]) for r in t]
    vtk_first = [float(r["ref_first_s"]) for r in t]
    ours_first = [float(r["ours_first_s"]) for r in t]
    y = list(range(len(t)))
    procs = sorted({int(r.get("processes", 1) or 1) for r in t})
    who = "1 process" if procs == [1] else "/".join(map(str, procs)) + " forked processes"
    ax.barh([i + 0.3 for i in y], ours_first, 0.2, color="#a6c8e8", label="Voxel Voyage, first render of the view")
    ax.barh([i + 0.1 for i in y], ours, 0.2, color="#1f77b4", label=f"Voxel Voyage (numpy, {who}), repeated render")
    ax.barh([i - 0.1 for i in y], vtk, 0.2, color="#ff7f0e", label="VTK fixed-point ray caster, repeated render (2 threads)")
    ax.barh([i - 0.3 for i in y], vtk_first, 0.2, color="#ffc58a", label="VTK first render (gradient/normal set-up)")
    ax.set_yticks(y)
    ax.set_yticklabels(names, fontsize=7)
    ax.set_xlabel("seconds (best of N)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out + "/render_vs_vtk.png", dpi=110)
'''


def make_plots(json_path: Path, plots_dir: Path) -> bool:
    if not BENCH_PY.exists():
        return False
    plots_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
        fh.write(PLOT_SCRIPT)
        script = fh.name
    try:
        r = subprocess.run([str(BENCH_PY), script, str(json_path), str(plots_dir)], capture_output=True, text=True)
        if r.returncode != 0:
            print("plots failed:", r.stderr[-800:])
            return False
        return True
    finally:
        os.unlink(script)


def save_comparison_images(vol, plots_dir: Path, size: int, use_vtk: bool):
    """Side by side: ours | VTK for the shaded DVR and the MIP (docs/img/render_side_by_side.png)."""
    from PIL import Image

    cam = view_camera(vol, size=size, view=None, azimuth_deg=30, elevation_deg=20)
    tiles = []
    for kw, blend, tfname, shade in ((dict(mode="mip", step_mm=0.5), "mip", "CT-MIP", False),
                                     (dict(mode="dvr", tf="CT-Bone", step_mm=0.5), "composite", "CT-Bone", True)):
        tf = load_preset(tfname)
        res = render(vol, camera=cam, **kw)
        row = [display_rgb(res, tf)]
        if use_vtk:
            row.append(vtk_render(vol, cam, blend=blend, tf=tf, shade=shade, step_mm=0.5, repeats=0)["image"]
                       .astype(np.float32) / 255.0)
        tiles.append(np.concatenate(row, axis=1))
    img = (np.clip(np.concatenate(tiles, axis=0), 0, 1) * 255 + 0.5).astype(np.uint8)
    plots_dir.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).resize((img.shape[1] // 2, img.shape[0] // 2)).save(plots_dir / "render_side_by_side.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="256-class phantom and images, fewer steps")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--no-chest", action="store_true")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="threads of ours in the target rows (default 1)")
    ap.add_argument("--processes", type=int, default=None,
                    help="forked worker processes of ours in the target rows (default: automatic, 2 here)")
    ap.add_argument("--no-one-process", action="store_true",
                    help="do not also time ours in one process in the same run")
    ap.add_argument("--vtk-one-thread", action="store_true", help="also time VTK on one thread in the same run")
    ap.add_argument("--compare-threads", type=int, default=0,
                    help="also time ours in one process on this many threads in the same run (0: no)")
    ap.add_argument("--plots", default=str(REPO / "docs" / "img"))
    ap.add_argument("--json", default=str(OUT / "render.json"), help="where the results go")
    ap.add_argument("--replot", metavar="JSON", default=None, help="only redraw the plots from a results file")
    args = ap.parse_args(argv)
    if args.replot:
        return 0 if make_plots(Path(args.replot), Path(args.plots)) else 1
    size = 256 if args.quick else 512
    use_vtk = (not args.no_vtk) and vtk_available()
    if not args.no_vtk and not use_vtk:
        print("VTK bench environment not found (.venv-bench with vtk): VTK rows skipped")
    vol = colon_volume(size)
    print(f"colon phantom {vol.shape} {vol.spacing_mm} mm, images {size}^2, VTK {'on' if use_vtk else 'off'}",
          flush=True)
    result = {"machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()}, "size": size}
    tkw = dict(threads=args.threads, processes=args.processes, compare_threads=args.compare_threads or None,
               compare_one_process=not args.no_one_process, vtk_one_thread=args.vtk_one_thread)
    result["targets"] = targets(vol, size=size, repeats=args.repeats, use_vtk=use_vtk, label="colon phantom", **tkw)
    chest = None if args.no_chest else chest_volume()
    if chest is not None:
        result["targets"] += targets(chest, size=size, repeats=args.repeats, use_vtk=use_vtk, label="chest CT",
                                     **tkw)
    if not args.no_accuracy:
        steps = [2.0, 1.0, 0.5] if args.quick else [2.0, 1.0, 0.5, 0.25]
        result["accuracy"] = accuracy(vol, size=size // 2, steps=steps, ref_step=0.125, label="colon phantom")
    else:
        result["accuracy"] = []
    result["machine"]["load_avg_end"] = os.getloadavg()
    jpath = Path(args.json)
    jpath.parent.mkdir(parents=True, exist_ok=True)
    tmp = jpath.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    os.replace(tmp, jpath)
    cols = ["volume", "case", "processes", "ours_s", "ours_cpu_s", "ours_first_s", "ours_1_process_s",
            f"ours_{args.compare_threads}_threads_s", "reference", "ref_s", "ref_cpu_s", "ref_first_s", "ratio",
            "ratio_pairs_median", "ratio_pairs_range", "ref_1_thread_s", "ratio_vs_1_thread",
            "cpu_ratio", "target", "met",
            "image_rms_vs_vtk", "samples", "samples_brute_force", "reduction", "max_pixel_change"]
    print("\n## Targets\n")
    print(md_table(result["targets"], cols))
    if result["accuracy"]:
        print("\n## Step vs RMS error vs time (oblique view, colon phantom)\n")
        rows = [{**r, "rms_error": f"{r['rms_error']:.5f}"} for r in result["accuracy"]]
        rows = [{**r, "rms_vs_own_fine": f"{r['rms_vs_own_fine']:.5f}"} for r in rows]
        print(md_table(rows, ["mode", "engine", "step_mm", "accel", "seconds", "samples", "rms_error",
                              "rms_vs_own_fine"]))
    if make_plots(jpath, Path(args.plots)):
        print(f"\nplots in {args.plots}")
    save_comparison_images(vol, Path(args.plots), size, use_vtk)
    print(f"results in {jpath}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
