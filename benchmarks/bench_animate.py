"""Animation cost per frame: fast mode (marching cubes in canonical space, forward skinning)
and track mode (extracted once, then moved onto each frame's iso-surface) vs fast, and exact
mode (the faithful reference: extraction on a posed grid with root finding for every query),
on a quick-preset run.  The motion is interpolated to --upsample × its frames (a take at a
capture-like frame rate); each mode reports its mean s/frame, its first frame and the median
of the later ones (track mode extracts on the first).  The interior test of one skinned frame is
timed against its numpy reference (``interior``), and track mode at 256³ over a longer
interpolation of the take (``track_256_long``: --long-upsample, default 20×; the first frame's
extraction amortised as over a real sequence, peak RSS of its own process).  Writes
benchmarks/results/animate.json.

    python benchmarks/bench_animate.py [--run RUN --motion TAKE] [--no-exact]

Without --run it synthesises a small subject and trains 30 quick steps first (a few minutes).
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xavatar.animate.animator import animate


def _tiny_run(root: Path) -> tuple[Path, Path]:
    from xavatar.data.synth.config import SynthConfig
    from xavatar.data.synth.subject import synthesize_subject
    from xavatar.methods import get_method

    subject = root / "subject"
    synthesize_subject(subject, SynthConfig(train_takes=1, test_takes=1, frames=4, test_frames=2))
    get_method("xavatar").fit(
        subject, root / "run", get_method("xavatar").config("quick"), max_steps=30
    )
    return root / "run", subject / "test" / "Take1"


def color_paths(run: Path, motion: Path) -> dict:
    """One frame's mesh + colours with the texture field's normal taken from the posed mesh
    (default) vs from the field (−J⁻ᵀ∇f, the reference), and how far the colours differ."""
    from xavatar.animate.animator import load_motion
    from xavatar.methods import load_run
    from xavatar.model.extract import posed_mesh

    model, _ = load_run(run)
    _, params = load_motion(motion, model.body)
    with torch.no_grad():
        posed, cond = model.body(params[0:1]), model.body.condition(params[0:1])
    out = {}
    for res in (128, 256):
        times, colors = {}, {}
        for source in ("field", "mesh"):
            start = time.perf_counter()
            _, _, colors[source] = posed_mesh(model.avatar, cond, posed.bone_transforms, res,
                                              "fast", normals=source)  # fmt: skip
            times[source] = time.perf_counter() - start
        diff = np.abs(colors["mesh"].astype(float) - colors["field"].astype(float)).mean(1)
        out[res] = {"field_normals_s": times["field"], "mesh_normals_s": times["mesh"],
                    "ratio": times["field"] / times["mesh"],
                    "rgb_diff_mean": float(diff.mean()),
                    "rgb_diff_p95": float(np.percentile(diff, 95))}  # fmt: skip
        print(f"colours {res}³: field normals {times['field']:.2f} s, mesh normals "
              f"{times['mesh']:.2f} s ({out[res]['ratio']:.1f}x); |Δrgb| mean "
              f"{diff.mean():.2f}/255")  # fmt: skip
    return out


def interior_paths(run: Path, motion: Path, resolution: int = 256) -> dict:
    """The interior test of one raw skinned frame (``remove_interior``'s winding numbers at
    the vertices' 1 mm probes) four ways: the numpy bucket grid along +z (the reference), a
    new Embree BVH along +z and along the normals, and a refitted BVH along the normals (what
    track mode does on later frames).  Seconds each and whether they agree."""
    from xavatar.animate.animator import load_motion
    from xavatar.methods import load_run
    from xavatar.model.extract import canonical_surface
    from xavatar.model.meshing import WindingNumber, embree_winding_numbers, vertex_normals
    from xavatar.ops.embree import TriangleBVH

    model, _ = load_run(run)
    _, params = load_motion(motion, model.body)
    with torch.no_grad():
        posed, cond = model.body(params), model.body.condition(params)
        v0, f = canonical_surface(model.avatar, cond[:1], resolution)
        xc = torch.from_numpy(v0)[None]
        skin = model.avatar.deformer.forward_skinning
        picks = (0, min(3, params.batch_size - 1))
        frames = [skin(xc, posed.bone_transforms[i : i + 1])[0].numpy().astype(np.float64)
                  for i in picks]  # fmt: skip
    v = frames[-1]
    n = vertex_normals(v, f)
    probe = v + 1e-3 * n
    out, results = {"vertices": len(v), "faces": len(f)}, {}

    def timed(name, fn):
        start = time.perf_counter()
        results[name] = fn() >= 1
        out[f"{name}_s"] = time.perf_counter() - start

    timed("numpy_z", lambda: WindingNumber(v, f)(probe))
    timed("embree_z", lambda: embree_winding_numbers(v, f, probe))
    timed("embree_normals", lambda: embree_winding_numbers(v, f, probe, directions=n))
    bvh = TriangleBVH(frames[0], f)  # built for an earlier frame, refitted to this one
    timed("refit_normals", lambda: (bvh.update(v), embree_winding_numbers(
        v, f, probe, bvh=bvh, directions=n))[1])  # fmt: skip
    out["interior_vertices"] = int(results["numpy_z"].sum())
    for name in ("embree_z", "embree_normals", "refit_normals"):
        out[f"{name}_disagreements"] = int((results[name] != results["numpy_z"]).sum())
        out[f"ratio_numpy_vs_{name}"] = out["numpy_z_s"] / out[f"{name}_s"]
    print(f"interior test ({len(v)} vertices): numpy {out['numpy_z_s']:.2f} s, Embree +z "
          f"{out['embree_z_s']:.3f} s, along normals {out['embree_normals_s']:.3f} s, refitted "
          f"{out['refit_normals_s']:.3f} s; disagreements "
          f"{[out[k + '_disagreements'] for k in ('embree_z', 'embree_normals', 'refit_normals')]}"
          f" of {out['interior_vertices']} interior")  # fmt: skip
    return out


#: Components of at least this many faces count as parts of the avatar (surface_distances).
MAJOR_FACES = 200


def surface_distances(reference: Path, tracked: Path, every: int = 1) -> dict:
    """Every ``every``-th frame: symmetric mean and max vertex-to-surface distance (mm)
    between the meshes of two animate outputs, and their component counts (all, and those of
    at least ``MAJOR_FACES`` faces: interior removal leaves slivers of a few faces)."""
    import trimesh

    out = {"frames": [], "mean": [], "max": [], "components": [], "major_components": []}
    for k, a_path in enumerate(sorted(reference.glob("*_def.ply"))):
        if k % every:
            continue
        a = trimesh.load(a_path, process=False)
        b = trimesh.load(tracked / a_path.name, process=False)
        d1 = trimesh.proximity.closest_point(b, a.vertices[::2])[1]
        d2 = trimesh.proximity.closest_point(a, b.vertices[::2])[1]
        out["frames"].append(k)
        out["mean"].append(float(500 * (d1.mean() + d2.mean())))
        out["max"].append(float(1000 * max(d1.max(), d2.max())))
        parts = [a.split(only_watertight=False), b.split(only_watertight=False)]
        out["components"].append([len(p) for p in parts])
        out["major_components"].append([sum(len(m.faces) >= MAJOR_FACES for m in p)
                                        for p in parts])  # fmt: skip
    return out


def long_sequence(run: Path, motion: Path, factor: int, tmp: Path,
                  resolution: int = 256) -> dict:  # fmt: skip
    """Track mode over the motion interpolated to ``factor`` × its frames (a longer take, where
    the first frame's extraction is amortised as in a real sequence), in a child process so
    that its peak RSS is its own: frames, mean / first / later-median s per frame, peak RSS."""
    import resource
    import subprocess
    import sys

    long_motion = upsampled_motion(run, motion, factor, tmp / f"motion_x{factor}.npz")
    result = tmp / "long.json"
    code = ("import json, sys; from xavatar.animate.animator import animate; "
            f"s = animate({str(run)!r}, {str(long_motion)!r}, {str(tmp / 'long')!r}, "
            f"resolution={resolution}, mode='track', force=True); "
            f"json.dump(s['frame_seconds'], open({str(result)!r}, 'w'))")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, stderr=subprocess.DEVNULL)
    frames = json.loads(result.read_text())
    peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2  # KiB on Linux
    out = {"frames": len(frames), "s_per_frame": float(np.mean(frames)),
           "first_frame_s": frames[0], "later_frames_median_s": float(np.median(frames[1:])),
           "peak_rss_gb": peak_gb, "resolution": resolution}  # fmt: skip
    print(f"track {resolution}³ over {len(frames)} frames: {out['s_per_frame']:.2f} s/frame "
          f"(first {frames[0]:.2f} s, later median {out['later_frames_median_s']:.2f} s), "
          f"peak RSS {peak_gb:.2f} GB")  # fmt: skip
    return out


def upsampled_motion(run: Path, motion: Path, factor: int, path: Path) -> Path:
    """The motion's frames as an npz at 30 / ``factor`` fps, which animate reads at 30 fps:
    ``factor`` × as many frames, in-betweens interpolated (slerp) by the motion importer —
    a take at a capture-like frame rate, where tracking pays off."""
    from xavatar.animate.animator import load_motion
    from xavatar.methods import load_run
    from xavatar.motion.export import write_body_npz

    model, _ = load_run(run)
    _, params = load_motion(motion, model.body)
    write_body_npz(path, model.body, params, fps=30 / factor)
    return path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path)
    ap.add_argument("--motion", type=Path)
    ap.add_argument("--upsample", type=int, default=5,
                    help="interpolate the motion to this many times its frames (1: as it is)")
    ap.add_argument("--every", type=int, default=1, help="animate every n-th motion frame")
    ap.add_argument("--compare-every", type=int, default=3,
                    help="compare track and fast meshes on every n-th animated frame")
    ap.add_argument("--long-upsample", type=int, default=20,
                    help="also time track mode at 256³ on the motion interpolated to this many "
                         "times its frames, in its own process (peak RSS); 0: skip")
    ap.add_argument("--no-exact", action="store_true",
                    help="skip the exact-mode reference at 64³ and the colour paths (minutes)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "animate.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run, motion = (args.run, args.motion) if args.run else _tiny_run(tmp)
        take = motion  # the take as recorded (motion becomes its interpolation)
        if args.upsample > 1:
            motion = upsampled_motion(run, motion, args.upsample, tmp / "motion.npz")
        report = {"run": str(run), "upsample": args.upsample, "every": args.every,
                  "torch_threads": torch.get_num_threads()}  # fmt: skip

        def timed(mode: str, res: int, every: int = args.every) -> float:
            start = time.perf_counter()
            s = animate(run, motion, tmp / f"{mode}{res}", resolution=res, mode=mode,
                        every=every, force=True)  # fmt: skip
            per, frames = s["seconds_per_frame"], s["frame_seconds"]
            later = float(np.median(frames[1:])) if len(frames) > 1 else float("nan")
            report[f"{mode}_{res}_frames"] = len(frames)
            report[f"{mode}_{res}_first_frame_s"] = frames[0]
            report[f"{mode}_{res}_later_frames_median_s"] = later
            print(f"{mode:5s} {res:3d}³: {per:6.2f} s/frame over {len(frames)} frames (first "
                  f"{frames[0]:.2f} s, later median {later:.2f} s; "
                  f"{time.perf_counter() - start:.0f} s)")  # fmt: skip
            return per

        for res in (128, 256):
            report[f"track_{res}_s_per_frame"] = timed("track", res)
            report[f"fast_{res}_s_per_frame"] = timed("fast", res)
            report[f"ratio_fast_vs_track_{res}"] = (
                report[f"fast_{res}_s_per_frame"] / report[f"track_{res}_s_per_frame"]
            )
            report[f"track_vs_fast_{res}_mm"] = surface_distances(
                tmp / f"fast{res}", tmp / f"track{res}", args.compare_every
            )
            d, ratio = report[f"track_vs_fast_{res}_mm"], report[f"ratio_fast_vs_track_{res}"]
            print(f"track vs fast (reference) at {res}³: {ratio:.1f}x"
                  f" faster, mean distance {max(d['mean']):.3f} mm, max {max(d['max']):.1f} mm,"
                  f" components {d['components']} (≥ {MAJOR_FACES} faces:"
                  f" {d['major_components']})")  # fmt: skip
        if args.long_upsample > 0:
            report["track_256_long"] = long_sequence(run, take,
                                                     args.long_upsample, tmp)  # fmt: skip
        if args.no_exact:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(report, indent=1))
            return
        # the exact path (root finding for every grid query) is the faithful reference; it is
        # measured at 64³ on two frames because at 128³ it takes minutes per frame on a CPU
        sparse = max(1, report["track_128_frames"] * args.every // 2)
        report["fast_64_s_per_frame"] = timed("fast", 64, sparse)
        report["exact_64_s_per_frame"] = timed("exact", 64, sparse)
        report["ratio_exact_vs_fast_64"] = (
            report["exact_64_s_per_frame"] / report["fast_64_s_per_frame"]
        )
        print(f"fast vs exact (reference) at 64³: {report['ratio_exact_vs_fast_64']:.1f}x")
        report["colors"] = color_paths(run, motion)
        report["interior"] = interior_paths(run, motion)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
