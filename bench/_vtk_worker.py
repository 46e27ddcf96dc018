"""VTK side of bench/render.py: render one view with vtkFixedPointVolumeRayCastMapper.

Runs in the bench virtual environment (.venv-bench, which has VTK); never
imported by Voxel Voyage itself.  Reads a JSON job on stdin, writes the
8-bit RGB image (.npy) and prints a JSON line with the timings.

Job keys: volume_npy, spacing_mm, origin_mm, blend ("mip", "minip",
"composite", "average"), sample_distance_mm, threads, image_size,
camera {position_mm, look_at_mm, up, parallel_scale_mm}, scalar_opacity
[[v, a], ...], color [[v, r, g, b], ...], gradient_opacity [[g, f], ...] or
null, shade (bool), ambient, diffuse, specular, specular_power, repeats,
out_npy, interleaved (optional).

With ``interleaved`` true the job is one JSON line, and after the first render
the worker prints ``{"ready": ...}`` and then renders once for every line
``render`` it reads (printing that render's seconds), until ``done``: the bench
then alternates single renders of ours and VTK's, so that both see the same
moments of a machine whose speed drifts.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def main() -> int:
    first_line = sys.stdin.readline()
    job = json.loads(first_line if first_line.strip().startswith("{") and first_line.strip().endswith("}")
                     else first_line + sys.stdin.read())
    import vtk
    from vtk.util import numpy_support

    vtk.vtkObject.GlobalWarningDisplayOff()
    arr = np.load(job["volume_npy"], mmap_mode="r")
    nx, ny, nz = arr.shape
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*job["spacing_mm"])
    img.SetOrigin(*job["origin_mm"])
    flat = np.asarray(arr).ravel(order="F")  # x fastest, as VTK stores points
    vtk_arr = numpy_support.numpy_to_vtk(flat, deep=True, array_type=vtk.VTK_SHORT)
    img.GetPointData().SetScalars(vtk_arr)
    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(img)
    blend = job["blend"]
    if blend == "mip":
        mapper.SetBlendModeToMaximumIntensity()
    elif blend == "minip":
        mapper.SetBlendModeToMinimumIntensity()
    elif blend == "average":
        mapper.SetBlendModeToAverageIntensity()
    else:
        mapper.SetBlendModeToComposite()
    mapper.SetNumberOfThreads(int(job["threads"]))
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetSampleDistance(float(job["sample_distance_mm"]))
    mapper.SetImageSampleDistance(1.0)
    mapper.SetInteractiveSampleDistance(float(job["sample_distance_mm"]))
    prop = vtk.vtkVolumeProperty()
    ctf = vtk.vtkColorTransferFunction()
    for v, r, g, b in job["color"]:
        ctf.AddRGBPoint(v, r, g, b)
    otf = vtk.vtkPiecewiseFunction()
    for v, a in job["scalar_opacity"]:
        otf.AddPoint(v, a)
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(1.0)
    if job.get("gradient_opacity"):
        gtf = vtk.vtkPiecewiseFunction()
        for gv, f in job["gradient_opacity"]:
            gtf.AddPoint(gv, f)
        prop.SetGradientOpacity(gtf)
    else:
        prop.DisableGradientOpacityOn()
    prop.SetInterpolationTypeToLinear()
    if job.get("shade"):
        prop.ShadeOn()
        prop.SetAmbient(job["ambient"])
        prop.SetDiffuse(job["diffuse"])
        prop.SetSpecular(job["specular"])
        prop.SetSpecularPower(job["specular_power"])
    else:
        prop.ShadeOff()
    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)
    ren = vtk.vtkRenderer()
    ren.SetBackground(0, 0, 0)
    ren.AddVolume(volume)
    rw = vtk.vtkRenderWindow()
    rw.SetOffScreenRendering(1)
    rw.AddRenderer(ren)
    w, h = job["image_size"]
    rw.SetSize(int(w), int(h))
    cam = ren.GetActiveCamera()
    c = job["camera"]
    cam.SetPosition(*c["position_mm"])
    cam.SetFocalPoint(*c["look_at_mm"])
    cam.SetViewUp(*c["up"])
    cam.ParallelProjectionOn()
    cam.SetParallelScale(float(c["parallel_scale_mm"]))
    ren.ResetCameraClippingRange()
    # headlight as in our renderer (VTK's default light follows the camera)
    t0 = time.perf_counter()
    c0 = time.process_time()
    rw.Render()
    first = time.perf_counter() - t0
    first_cpu = time.process_time() - c0
    times = []
    cpus = []

    def render_once():
        volume.Modified()
        t0 = time.perf_counter()
        c0 = time.process_time()
        rw.Render()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)

    if job.get("interleaved"):
        print(json.dumps({"ready": True, "first_seconds": first}), flush=True)
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "done":
                break
            if cmd != "render":
                raise SystemExit(f"unknown command {cmd!r}")
            render_once()
            print(json.dumps({"seconds": times[-1], "cpu_seconds": cpus[-1]}), flush=True)
    else:
        for _ in range(int(job.get("repeats", 3))):
            render_once()
    w2i = vtk.vtkWindowToImageFilter()
    w2i.SetInput(rw)
    w2i.ReadFrontBufferOff()
    w2i.Update()
    out = numpy_support.vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars())
    rgb = out.reshape(int(h), int(w), -1)[::-1, :, :3].copy()
    np.save(job["out_npy"], rgb)
    print(json.dumps({"first_seconds": first, "first_cpu_seconds": first_cpu, "seconds": float(np.median(times)),
                      "all_seconds": times, "all_cpu_seconds": cpus,
                      "vtk_version": vtk.vtkVersion.GetVTKVersion(), "window": rw.GetClassName()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
