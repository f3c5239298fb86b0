"""Animation cost: `rdv-sumo animate` on a Berlin-Adlershof run folder, on one core.

Flies one Berlin mission (not timed) into a temporary run folder, then times, in this process:
reading the run folder, drawing the static background (network, route, panel) once, and
drawing + encoding every frame to H.264 MP4 (ffmpeg with one thread); optionally the same as a
GIF.  The target is a 60 s mission animated in at most 20 s.  The last line printed is one JSON
object with the figures.  `--frame FILE` also writes one frame (three steps before the
decision, 960×540, 256 colours) as a small PNG: docs/img/animate-frame.png is made so.

    python benchmarks/animate.py [--seed 0] [--fps 10] [--gif] [--frame FILE.png]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S_PER_60S = 20.0


def write_frame(run, out: Path) -> None:
    """One frame (three steps before the decision) at 960×540 in 256 colours, for docs/missions.md."""
    from PIL import Image

    from rdv_sumo.viz.animate import HEIGHT_PX, WIDTH_PX, _Frames

    step = max((run.decision_index or 0) - 3, 0)
    rgba = bytes(_Frames(run).frame(step))
    image = Image.frombuffer("RGBA", (WIDTH_PX, HEIGHT_PX), rgba, "raw", "RGBA", 0, 1)
    small = image.convert("RGB").resize((960, 540), Image.Resampling.LANCZOS)
    small.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(
        out, optimize=True
    )
    print(f"frame {step} → {out} ({out.stat().st_size / 1e3:.0f} kB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--gif", action="store_true", help="time a GIF too")
    parser.add_argument("--frame", default=None, help="write one small frame to this PNG file")
    args = parser.parse_args()

    from rdv_sumo.cli.main import main as cli

    with tempfile.TemporaryDirectory(prefix="rdv-sumo-bench-animate-") as tmp:
        run_dir = Path(tmp) / "run"
        code = cli(
            [
                "run",
                str(ROOT / "scenarios" / "berlin_adlershof.toml"),
                "--seed",
                str(args.seed),
                "--out",
                str(run_dir),
                "--no-figures",
            ]
        )
        if code != 0:
            raise SystemExit(f"the Berlin mission did not run (exit {code})")

        from rdv_sumo.outputs import write_figure
        from rdv_sumo.viz.animate import _Frames, animate
        from rdv_sumo.viz.map import map_figure
        from rdv_sumo.viz.rundata import RunData

        t0 = time.perf_counter()
        run = RunData.load(run_dir)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        _Frames(run)  # the network read (cached afterwards) and the static background
        t_setup_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        animate(run, run_dir / "animation.mp4", fps=args.fps)
        t_mp4 = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_figure(run_dir / "map.png", map_figure(run))
        t_map = time.perf_counter() - t0
        t_gif = None
        if args.gif:
            t0 = time.perf_counter()
            animate(run, run_dir / "animation.gif", fps=args.fps)
            t_gif = time.perf_counter() - t0
        size = (run_dir / "animation.mp4").stat().st_size
        if args.frame:
            write_frame(run, Path(args.frame))

    frames = len(run.log)
    mission_s = float(run.summary["mission_time_s"])
    total = t_load + t_setup_cold + t_mp4  # a cold `rdv-sumo animate`, without Python start-up
    per_60 = total * 60.0 / mission_s
    print(f"Berlin mission of {mission_s:.0f} s, {frames} frames at 1280×720")
    print(f"  read run folder             {t_load:6.2f} s")
    print(f"  network + background (cold) {t_setup_cold:6.2f} s")
    print(
        f"  animate → MP4 (warm net)    {t_mp4:6.2f} s  ({1e3 * t_mp4 / frames:.0f} ms/frame, "
        f"{size / 1e6:.2f} MB)"
    )
    if t_gif is not None:
        print(f"  animate → GIF               {t_gif:6.2f} s")
    print(f"  map.png                     {t_map:6.2f} s")
    print(
        f"  cold total {total:.2f} s → {per_60:.1f} s per 60 s of mission "
        f"(target ≤ {TARGET_S_PER_60S:.0f} s)"
    )
    print(
        json.dumps(
            {
                "benchmark": "animate",
                "scenario": "berlin_adlershof",
                "seed": args.seed,
                "frames": frames,
                "mission_time_s": mission_s,
                "width_px": 1280,
                "height_px": 720,
                "load_s": round(t_load, 3),
                "setup_cold_s": round(t_setup_cold, 3),
                "mp4_s": round(t_mp4, 3),
                "ms_per_frame": round(1e3 * t_mp4 / frames, 1),
                "gif_s": None if t_gif is None else round(t_gif, 3),
                "map_png_s": round(t_map, 3),
                "cold_total_s": round(total, 3),
                "s_per_60s_mission": round(per_60, 2),
                "target_s_per_60s_mission": TARGET_S_PER_60S,
                "target_met": per_60 <= TARGET_S_PER_60S,
            }
        )
    )


if __name__ == "__main__":
    main()
