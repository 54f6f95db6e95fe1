"""Wall time of the paper's experiments, with real-time factors.

A, B and C on the simulation backend (PyBullet lab, VICON, radio, cameras, bag), D on the ideal
backend (the full 35 iterations of 200 agents) and, with ``--with-d-sim``, D on the simulation
backend (long). The baseline, measured in the same run, is the wall clock itself: the real-time
factor is simulated seconds per wall second (above 1: faster than real time). For C the run is
repeated without pictures and bag, and the ratio says what the outputs cost; and without the
pictures alone (video and time-lapse), for the share of the run frame rendering takes: the CPU of
the run's drawing, of the thread feeding the encoder and of the encoder's process (ffmpeg), each
against the run's CPU, and the video's frame rate, size and PSNR (every 10th frame as sent to the
encoder against the same frame decoded from the file).

    python bench/experiments.py [--repeats N] [--with-d-sim] [--with-d-damage] [--only a,b,c,d]
                                [--skip-bare] [--video-fps F]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

# The repository first: bench/hil.py and bench/testbed.py would shadow the packages.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import imageio_ffmpeg  # noqa: E402
import numpy as np  # noqa: E402

import testbed.timelapse  # noqa: E402
from guidance.psg import Damage  # noqa: E402
from hil.run.config import load_experiment  # noqa: E402
from hil.run.execute import execute  # noqa: E402


class KeptFrames:
    """Every ``every``-th I420 frame the run's video writer is given (none when ``every`` is 0),
    and their PSNR against the same frames decoded from the written file."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.frames: dict[int, np.ndarray] = {}
        self._append = testbed.timelapse.VideoWriter.append_i420

    def __enter__(self) -> "KeptFrames":
        if self.every:
            kept, append, every = self.frames, self._append, self.every

            def keep(writer, yuv):
                if writer.frames_written % every == 0:
                    kept[writer.frames_written] = np.array(yuv, copy=True)
                append(writer, yuv)

            testbed.timelapse.VideoWriter.append_i420 = keep
        return self

    def __exit__(self, *exc) -> None:
        testbed.timelapse.VideoWriter.append_i420 = self._append

    def psnr_db(self, video: Path) -> list[float]:
        """PSNR (dB, over Y, U and V) of each kept frame against its decoded copy."""
        if not self.frames:
            return []
        shape = next(iter(self.frames.values())).shape
        reader = imageio_ffmpeg.read_frames(str(video), pix_fmt="yuv420p", bits_per_pixel=12)
        next(reader)
        out = []
        for k, raw in enumerate(reader):
            if k in self.frames:
                decoded = np.frombuffer(raw, np.uint8).reshape(shape).astype(float)
                mse = float(np.mean((decoded - self.frames[k]) ** 2))
                out.append(float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse))
        return out


def timed(name: str, backend: str, damage_fraction: float = 0.0, psnr_every: int = 0,
          video_fps: float | None = None, **outputs) -> tuple[float, float, dict]:
    exp = load_experiment(name)
    if video_fps:  # the video's frame rate: the room camera's
        outputs["camera"] = dataclasses.replace(exp.outputs.camera, rate_hz=video_fps)
    if damage_fraction:
        # Issue 8's claim: 20 % of the agents lost at iteration 20, the formation repaired by 35.
        rng = np.random.default_rng(exp.seed)
        lost = tuple(int(i) for i in rng.choice(exp.vehicles.count,
                                                int(damage_fraction * exp.vehicles.count),
                                                replace=False))
        psg = dataclasses.replace(exp.psg, damage=(Damage(iteration=20, agents=lost),))
        text, source = exp.text, exp.source
        exp = dataclasses.replace(exp, psg=psg)
        object.__setattr__(exp, "text", text)
        object.__setattr__(exp, "source", source)
    if outputs:
        exp = exp.with_outputs(**outputs)
    with tempfile.TemporaryDirectory() as d, KeptFrames(psnr_every) as kept:
        t0, c0, k0 = time.perf_counter(), _cpu(), _cpu(children_only=True)
        report = execute(exp, backend, Path(d))
        wall = time.perf_counter() - t0
        report["cpu_s"] = _cpu() - c0  # this process's threads and its children (ffmpeg)
        report["children_cpu_s"] = _cpu(children_only=True) - k0  # the video encoder's process
        if report.get("video"):
            report["psnr_db"] = kept.psnr_db(Path(d) / report["video"])
    return wall, report["duration_s"], report


def frame_costs(name: str) -> tuple[float, float]:
    """Median wall time of one 1280 x 720 video frame of ``name``'s room: rendered by PyBullet's
    TinyRenderer (the old way, the baseline) and drawn over the one render (the new way), s."""
    from hil.backends.sim import make_sim

    be = make_sim(load_experiment(name))
    try:
        pics = be.pictures
        pos, quat = pics._poses()
        pics.background()
        rendered, drawn = [], []
        for _ in range(5):
            t0 = time.perf_counter()
            pics.camera.capture(0.0)
            rendered.append(time.perf_counter() - t0)
        for _ in range(30):
            t0 = time.perf_counter()
            pics.draw(1.0, pos + [0.0, 0.0, 1.0], quat)
            drawn.append(time.perf_counter() - t0)
        return statistics.median(rendered), statistics.median(drawn)
    finally:
        be.fleet.close()
        be.close()


def _cpu(children_only: bool = False) -> float:
    """CPU seconds of this process (every thread) and of its finished children (the encoder):
    on a shared machine a steadier measure of what the run costs than the wall clock."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return (0.0 if children_only else own.ru_utime + own.ru_stime) + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--with-d-sim", action="store_true")
    ap.add_argument("--with-d-damage", action="store_true",
                    help="D on the ideal backend with 20 %% of the agents lost at iteration 20")
    ap.add_argument("--only", default="a,b,c,d")
    ap.add_argument("--video-fps", type=float, default=None,
                    help="C: the video's frame rate (default: the experiment's camera rate_hz)")
    ap.add_argument("--skip-bare", action="store_true",
                    help="C: no run without every output (the pictures' share only)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cases = {
        "a": ("a_scp_four_bars", "sim"),
        "b": ("b_mpc_scp_one_bar", "sim"),
        "c": ("c_psg_mpc_quadrants", "sim"),
        "d": ("d_swarm_200_i", "ideal"),
    }
    chosen = [c for c in args.only.split(",") if c in cases]
    if args.with_d_sim:
        cases["d-sim"] = ("d_swarm_200_i", "sim")
        chosen.append("d-sim")
    if args.with_d_damage:
        cases["d-damage"] = ("d_swarm_200_i", "ideal")
        chosen.append("d-damage")
    print(f"{'experiment':24s} {'backend':7s} {'wall s':>8s} {'sim s':>8s} {'RTF':>6s}  result")
    for key in chosen:
        name, backend = cases[key]
        walls, sims, cpus, draw_cpus, feed_cpus, enc_cpus = [], [], [], [], [], []
        for _ in range(args.repeats):
            wall, sim, rep = timed(name, backend, 0.2 if key == "d-damage" else 0.0,
                                   psnr_every=10 if key == "c" else 0,
                                   video_fps=args.video_fps if key == "c" else None)
            walls.append(wall)
            sims.append(sim)
            cpus.append(rep["cpu_s"])
            draw_cpus.append(rep.get("pictures_cpu_s", 0.0))
            feed_cpus.append(rep.get("pictures_feed_cpu_s", 0.0))
            enc_cpus.append(rep["children_cpu_s"])
        w, s = statistics.median(walls), statistics.median(sims)
        extra = (f"hellinger {rep['hellinger'][0]:.3f} -> {rep['hellinger'][-1]:.3f}, "
                 f"transitions {rep['transitions'][0]} -> {rep['transitions'][-1]}, "
                 f"near misses < Rcol after iteration 1: {sum(n[0] for n in rep['near_misses'][1:])}"
                 if rep["hellinger"] else f"min sep {rep['min_separation_m']} m")
        if key == "d-damage":
            extra += f", hellinger at 20/21: {rep['hellinger'][19]:.3f}/{rep['hellinger'][20]:.3f}"
        print(f"{name:24s} {backend:7s} {w:8.1f} {s:8.1f} {s / w:6.2f}  {rep['ended_by']}, {extra}")
        if key == "c" and not args.skip_bare:
            bare = statistics.median(timed(name, backend, timelapse=False, video=False, bag=False,
                                           figures=False)[0] for _ in range(args.repeats))
            print(f"{'  C without outputs':24s} {backend:7s} {bare:8.1f} {s:8.1f} {s / bare:6.2f}  "
                  f"outputs cost x{w / bare:.2f} of the bare run")
        if key == "c":
            runs = [timed(name, backend, timelapse=False, video=False) for _ in range(args.repeats)]
            no_pics = statistics.median(r[0] for r in runs)
            cpu_with = statistics.median(cpus)
            cpu_without = statistics.median(r[2]["cpu_s"] for r in runs)
            drawing, encoder = statistics.median(draw_cpus), statistics.median(enc_cpus)
            feeding = statistics.median(feed_cpus)
            print(f"{'  C without pictures':24s} {backend:7s} {no_pics:8.1f} {s:8.1f} "
                  f"{s / no_pics:6.2f}  pictures ({rep.get('video_size')} video of "
                  f"{rep.get('video_frames')} frames at {rep.get('video_speed')}x, "
                  f"{len(rep.get('timelapse', []))} time-lapses): wall {100 * (w - no_pics) / w:.0f} %, "
                  f"CPU {100 * (cpu_with - cpu_without) / cpu_with:.0f} % ({cpu_with:.1f} s against "
                  f"{cpu_without:.1f} s, encoder included) of the run; drawing in the run's "
                  f"thread {rep.get('pictures_wall_s')} s ({100 * rep.get('pictures_wall_s', 0) / w:.0f} % of its wall)")
            print(f"{'  pictures CPU, measured':24s} drawing in the run's thread {drawing:.2f} s "
                  f"({100 * drawing / cpu_with:.1f} % of the run's CPU), feeding the encoder "
                  f"{feeding:.2f} s ({100 * feeding / cpu_with:.1f} %), encoder process (ffmpeg) "
                  f"{encoder:.2f} s ({100 * encoder / cpu_with:.1f} %): "
                  f"{100 * (drawing + feeding + encoder) / cpu_with:.1f} % together (medians)")
            psnr = rep.get("psnr_db") or [float("nan")]
            print(f"{'  video':24s} {rep.get('video_fps')} fps, {rep.get('video_frames')} frames, "
                  f"{rep.get('video_duration_s')} s for a {rep['duration_s']:.1f} s flight, "
                  f"{rep.get('video_bytes', 0) / 1e6:.2f} MB; PSNR of every 10th frame against the "
                  f"frame sent: min {min(psnr):.1f} dB, median {statistics.median(psnr):.1f} dB")
            rendered, drawn = frame_costs(name)
            print(f"{'  one 1280x720 frame':24s} rendered by TinyRenderer {1000 * rendered:.0f} ms, "
                  f"drawn {1000 * drawn:.1f} ms (x{rendered / drawn:.0f} faster)")


if __name__ == "__main__":
    main()
