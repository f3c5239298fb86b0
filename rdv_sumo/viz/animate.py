"""`rdv-sumo animate RUN_DIR`: a video of the mission, one frame per log step (of a fleet
run's folder: every drone, every mission's car and the orders, one frame per fleet step).

Each frame shows the network (or the straight road) and the route, the car, the UAS with its
track coloured by phase, the current plan's four waypoints (PNR, RDV, landing, abort) and
paths, the 95 % band of the car's predicted position at the rendezvous, an energy gauge (energy
left, reserve, what the current plan needs), the phase, ρ against the risk threshold and the
clocks.  MP4 (H.264) or, for a .gif name, GIF, written by imageio-ffmpeg's ffmpeg.

Fast by blitting: the static figure (network, route, depot, ρ curve, panel text) is drawn once;
per frame the saved background is restored and only the moving artists are drawn onto it, and
the Agg buffer goes to ffmpeg as raw RGBA.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Rectangle

from rdv_sumo.errors import UserError
from rdv_sumo.viz import style
from rdv_sumo.viz.fleetdata import GROUND, FleetRunData
from rdv_sumo.viz.map import draw_background, extent, network_for, phase_segments
from rdv_sumo.viz.network import load_network_view
from rdv_sumo.viz.rundata import RunData, RunFolderError

WIDTH_PX, HEIGHT_PX = 1280, 720
_MAP_BOX = (0.045, 0.075, 0.60, 0.86)  # figure fractions: left, bottom, width, height


class AnimationError(UserError):
    """The video cannot be made as asked (its name, its frame rate)."""


class _Frames:
    """The figure and its moving artists; `frame(i)` returns the RGBA bytes of step i."""

    def __init__(self, run: RunData, net_file: str | Path | None = None) -> None:
        if not run.has_waypoints:
            raise RunFolderError(
                f"{run.run_dir or 'the run'}: log.parquet has no waypoint "
                "columns (wp1_x_m … wp4_y_m); re-run the mission with this "
                "version of `rdv-sumo run`"
            )
        self.run = run
        net = network_for(run, net_file)
        self.fig = fig = style.figure(
            WIDTH_PX / style.VIDEO_DPI, HEIGHT_PX / style.VIDEO_DPI, dpi=style.VIDEO_DPI
        )
        fig.set_facecolor("white")
        self.ax = ax = fig.add_axes(_MAP_BOX)
        wps, bands = run.waypoints(), run.bands()
        band = run.decision_band()
        aspect = (_MAP_BOX[2] * WIDTH_PX) / (_MAP_BOX[3] * HEIGHT_PX)
        box = extent(
            [
                run.uas_xy,
                run.car_xy[run.car_active],
                wps.reshape(-1, 2),
                run.route_stretch(*band) if band else np.empty((0, 2)),
                *[
                    p
                    for p in (run.uas_point(k) for k in ("start_m", "landing_m", "abort_m"))
                    if p is not None
                ],
            ],
            margin=0.12,
            aspect=aspect,
        )
        draw_background(ax, run, net, box)
        ax.set_title(run.title, fontsize=style.TITLE_SIZE + 2, loc="left")
        self._wps, self._bands = wps, bands
        self._segs, self._colors = phase_segments(run)
        self._build_artists()
        self._build_panel()
        self.animated: list[Any] = [
            self.band_line,
            self.trail,
            self.plan_line,
            self.abort_line,
            *self.wp_markers,
            self.car_marker,
            self.uas_marker,
            self.time_text,
            self.phase_text,
            self.rho_text,
            self.plan_text,
            self.dist_text,
            self.gauge_bar,
            self.gauge_need,
            self.need_label,
            self.rho_cursor,
        ]
        for a in self.animated:
            a.set_animated(True)
        self.fig.canvas.draw()
        self._background = self.fig.canvas.copy_from_bbox(self.fig.bbox)

    # --- artists ---------------------------------------------------------------------------

    def _build_artists(self) -> None:
        ax = self.ax
        (self.band_line,) = ax.plot(
            [],
            [],
            color=style.BAND_COLOR,
            lw=style.BAND_WIDTH + 2,
            alpha=style.BAND_ALPHA,
            solid_capstyle="butt",
            zorder=3,
        )
        self.trail = LineCollection([], linewidths=2.4, zorder=5)
        ax.add_collection(self.trail)
        (self.plan_line,) = ax.plot(
            [], [], "-", color=style.PLAN_COLOR, lw=1.0, alpha=0.7, zorder=4
        )
        (self.abort_line,) = ax.plot(
            [], [], "--", color=style.PLAN_COLOR, lw=1.0, alpha=0.7, zorder=4
        )
        self.wp_markers = []
        for _, marker, color, _ in style.WAYPOINTS:
            (m,) = ax.plot([], [], marker, color=color, mec="k", mew=0.7, ms=11, zorder=7)
            self.wp_markers.append(m)
        (self.car_marker,) = ax.plot(
            [], [], "s", color=style.CAR_COLOR, mec="k", mew=0.8, ms=10, zorder=8
        )
        (self.uas_marker,) = ax.plot(
            [], [], "o", color=style.UAS_COLOR, mec="k", mew=1.2, ms=11, zorder=9
        )
        # Legend of what moves (proxies drawn once, in the background).
        proxies = [
            ax.plot([], [], "s", color=style.CAR_COLOR, mec="k", ms=8, label="car")[0],
            ax.plot([], [], "o", color=style.UAS_COLOR, mec="k", ms=8, label="UAS")[0],
            ax.plot(
                [],
                [],
                color=style.BAND_COLOR,
                lw=6,
                alpha=style.BAND_ALPHA,
                label="car at RDV: 95 % band",
            )[0],
        ]
        proxies += [
            ax.plot([], [], m, color=c, mec="k", ms=8, label=n)[0] for _, m, c, n in style.WAYPOINTS
        ]
        ax.legend(
            handles=proxies,
            loc="upper left",
            fontsize=style.SMALL_SIZE + 0.5,
            framealpha=0.9,
            ncol=2,
        )

    def _build_panel(self) -> None:
        fig, run = self.fig, self.run
        s = run.summary
        # Text block.
        self.ax_text = tx = fig.add_axes((0.68, 0.50, 0.30, 0.44))
        tx.set_axis_off()
        tx.set_xlim(0, 1)
        tx.set_ylim(0, 1)
        tx.text(
            0,
            0.97,
            f"outcome: {s.get('outcome')}",
            va="top",
            color=style.OUTCOME_COLORS.get(str(s.get("outcome")), "k"),
            **style.text(fontsize=13, weight="bold"),
        )
        reason = str(s.get("reason") or "")
        tx.text(
            0,
            0.86,
            reason[:60] + ("…" if len(reason) > 60 else ""),
            va="top",
            **style.text(fontsize=style.SMALL_SIZE + 1, color="0.3"),
        )
        kw = style.text(fontsize=12, va="top")
        self.time_text = tx.text(0, 0.74, "", **kw)
        self.phase_text = tx.text(0, 0.60, "", **style.text(fontsize=14, va="top", weight="bold"))
        self.rho_text = tx.text(0, 0.46, "", **kw)
        self.plan_text = tx.text(0, 0.32, "", **kw)
        self.dist_text = tx.text(0, 0.18, "", **kw)
        # Energy gauge: a vertical bar, the reserve and what the current plan needs.
        self.ax_gauge = g = fig.add_axes((0.93, 0.075, 0.035, 0.40))
        e0 = max(run.initial_energy_J, float(np.nanmax(run.log["energy_J"])))
        g.set_xlim(0, 1)
        g.set_ylim(0, e0)
        g.set_xticks([])
        g.yaxis.tick_right()
        g.tick_params(labelsize=style.SMALL_SIZE)
        g.set_title("energy (J)", fontsize=style.SMALL_SIZE + 1)
        g.add_patch(Rectangle((0, 0), 1, e0, color=style.GAUGE_BACK, zorder=0))
        g.axhline(run.reserve_energy_J, color="k", lw=1.2, ls=":", zorder=3)
        self.gauge_bar = Rectangle((0.1, 0), 0.8, 0, color=style.GAUGE_OK, zorder=1)
        g.add_patch(self.gauge_bar)
        (self.gauge_need,) = g.plot([0, 1], [np.nan, np.nan], color="k", lw=2.0, zorder=4)
        g.text(
            -0.15,
            run.reserve_energy_J,
            "reserve",
            ha="right",
            va="center",
            **style.text(fontsize=style.SMALL_SIZE),
        )
        self.need_label = g.text(
            -0.15, 0, "", ha="right", va="center", **style.text(fontsize=style.SMALL_SIZE)
        )
        # ρ against the threshold over the mission, with a cursor.
        self.ax_rho = r = fig.add_axes((0.70, 0.11, 0.19, 0.32))
        t = run.times
        rho = run.log["rho_J"].to_numpy(float) if "rho_J" in run.log else np.full(len(t), np.nan)
        r.plot(t, rho, color=style.CAR_COLOR, lw=1.3, label="ρ")
        if math.isfinite(run.max_risk_J):
            r.axhline(run.max_risk_J, color=style.CAR_COLOR, ls="--", lw=1, label="threshold")
        if s.get("decision_time_s") is not None:
            r.axvline(s["decision_time_s"], color="0.4", ls=":", lw=1)
        r.set_xlim(t[0], max(t[-1], t[0] + 1))
        top = np.nanmax(
            np.append(
                rho[np.isfinite(rho)], run.max_risk_J if math.isfinite(run.max_risk_J) else 1.0
            )
        )
        r.set_ylim(0, 1.15 * max(top, 1.0))
        r.set_xlabel("mission time (s)")
        r.set_ylabel("downside potential ρ (J)")
        style.style_axes(r)
        r.legend(fontsize=style.SMALL_SIZE, loc="upper right")
        (self.rho_cursor,) = r.plot([t[0], t[0]], [0, 1.15 * max(top, 1.0)], color="k", lw=1)

    # --- one frame -------------------------------------------------------------------------

    def update(self, i: int) -> None:
        run, log = self.run, self.run.log
        row = log.iloc[i]
        uas = run.uas_xy[i]
        phase = str(row["phase"])
        color = style.PHASE_COLORS.get(phase, "k")
        self.trail.set_segments(self._segs[:i])
        self.trail.set_color(self._colors[:i])
        self.uas_marker.set_data([uas[0]], [uas[1]])
        self.uas_marker.set_markerfacecolor(color)
        car = run.car_xy[i]
        active = bool(run.car_active[i])
        self.car_marker.set_data([car[0]], [car[1]])
        self.car_marker.set_alpha(1.0 if active else 0.3)
        wp = self._wps[i]
        if np.isnan(wp).any():
            for a in (self.plan_line, self.abort_line, *self.wp_markers):
                a.set_data([], [])
        else:
            path = np.vstack([uas, wp[0], wp[1], wp[2]])
            self.plan_line.set_data(path[:, 0], path[:, 1])
            self.abort_line.set_data([wp[0, 0], wp[3, 0]], [wp[0, 1], wp[3, 1]])
            for m, (x, y) in zip(self.wp_markers, wp):
                m.set_data([x], [y])
        lo, hi = self._bands[i]
        stretch = run.route_stretch(lo, hi) if math.isfinite(lo) and math.isfinite(hi) else None
        if stretch is not None and len(stretch) >= 2:
            self.band_line.set_data(stretch[:, 0], stretch[:, 1])
        else:
            self.band_line.set_data([], [])

        t = float(row["time_s"])
        world = row.get("world_time_s", math.nan)
        clock = f"t = {t:5.1f} s" + (
            f"   (SUMO {world:.0f} s)" if run.world == "sumo" and math.isfinite(world) else ""
        )
        self.time_text.set_text(clock)
        self.phase_text.set_text(f"phase: {style.PHASE_LABELS.get(phase, phase)}")
        self.phase_text.set_color(color)
        rho = float(row.get("rho_J", math.nan))
        thr = run.max_risk_J
        decided = run.summary.get("rho_at_decision_J")
        if math.isfinite(rho):
            self.rho_text.set_text(
                f"ρ = {rho:6.1f} J" + (f"   (max {thr:.0f} J)" if math.isfinite(thr) else "")
            )
        elif decided is not None and i >= (run.decision_index or 0):
            self.rho_text.set_text(f"ρ at decision = {decided:.1f} J")
        else:
            self.rho_text.set_text("ρ = —")
        t1 = float(row.get("t1_s", math.nan))
        width = hi - lo if math.isfinite(lo) and math.isfinite(hi) else math.nan
        self.plan_text.set_text(
            (f"t₁ = {t1:5.1f} s" if math.isfinite(t1) else "t₁ = —")
            + (f"   band {width:4.0f} m" if math.isfinite(width) else "")
        )
        d = float(np.hypot(*(uas - car)))
        self.dist_text.set_text(f"UAS–car {d:6.0f} m")

        e = float(row["energy_J"])
        self.gauge_bar.set_height(e)
        need = sum(float(row.get(f"E{k}_J", math.nan)) for k in (1, 2, 3))
        low = e - run.reserve_energy_J < (need if math.isfinite(need) else 0.0)
        self.gauge_bar.set_color(style.GAUGE_LOW if low else style.GAUGE_OK)
        if math.isfinite(need) and bool(row.get("plan_ok", False)):
            level = e - need  # what would be left after the planned mission
            self.gauge_need.set_ydata([level, level])
            self.need_label.set_position((-0.15, level))
            self.need_label.set_text("after plan")
        else:
            self.gauge_need.set_ydata([np.nan, np.nan])
            self.need_label.set_text("")
        self.rho_cursor.set_xdata([t, t])

    def frame(self, i: int) -> memoryview:
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        self.update(i)
        for a in self.animated:
            a.axes.draw_artist(a)
        return canvas.buffer_rgba()

    def __len__(self) -> int:
        return len(self.run.log)


def animate(
    run: RunData | FleetRunData,
    out: str | Path,
    fps: float = 10.0,
    net_file: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write the video of `run` to `out` (.mp4, or .gif): one frame per log step of a
    mission, or per fleet step of a fleet run."""
    _check_video(out, fps)
    frames = (
        _FleetFrames(run, net_file) if isinstance(run, FleetRunData) else _Frames(run, net_file)
    )
    return _encode(frames, Path(out), fps, progress)


def _check_video(out: str | Path, fps: float) -> None:
    suffix = Path(out).suffix.lower()
    if fps <= 0:
        raise AnimationError(f"--fps must be positive, got {fps:g}")
    if suffix != ".gif" and suffix not in (".mp4", ".m4v", ".mov"):
        raise AnimationError(f"--out {Path(out).name}: name a .mp4 (or .m4v, .mov) or a .gif file")


def _encode(
    frames: Any, out: Path, fps: float, progress: Callable[[int, int], None] | None
) -> Path:
    """Every frame of `frames` (len, frame(i) → RGBA bytes) through ffmpeg into `out`, via a
    temporary file renamed into place (no half-written video)."""
    import imageio_ffmpeg

    gif = out.suffix.lower() == ".gif"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{out.suffix}")  # ffmpeg picks the muxer by suffix
    if gif:  # one palette per frame, streamed (no frame is held back)
        options = dict(
            codec="gif",
            pix_fmt_out="pal8",
            quality=None,
            output_params=[
                "-vf",
                "split[a][b];[a]palettegen=stats_mode=single[p];[b][p]paletteuse=new=1",
                "-loop",
                "0",
            ],
        )
    else:
        options = dict(
            codec="libx264",
            pix_fmt_out="yuv420p",
            quality=None,
            output_params=[
                "-preset",
                "veryfast",
                "-crf",
                "23",
                "-threads",
                "1",
                "-movflags",
                "+faststart",
            ],
        )
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (WIDTH_PX, HEIGHT_PX),
        pix_fmt_in="rgba",
        fps=fps,
        macro_block_size=16,
        ffmpeg_log_level="error",
        **options,
    )
    try:
        writer.send(None)
        for i in range(len(frames)):
            writer.send(bytes(frames.frame(i)))
            if progress:
                progress(i + 1, len(frames))
        writer.close()
        tmp.replace(out)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return out


_TRAIL_S = 30.0  # how much of a drone's flight the fleet video keeps behind it (s)


class _FleetFrames:
    """A fleet run's figure: the network and the depots drawn once; per step every airborne
    drone (coloured by its phase) with its last 30 s of track, every mission's car, and the
    orders' destinations by state (waiting, on a car, delivered, given up)."""

    def __init__(self, fleet: FleetRunData, net_file: str | Path | None = None) -> None:
        self.fleet = fleet
        net = load_network_view(fleet.network_file(net_file))
        self.fig = fig = style.figure(
            WIDTH_PX / style.VIDEO_DPI, HEIGHT_PX / style.VIDEO_DPI, dpi=style.VIDEO_DPI
        )
        fig.set_facecolor("white")
        ax = fig.add_axes((0.03, 0.05, 0.72, 0.90))
        xmin, ymin, xmax, ymax = net.bounds_m
        ax.add_collection(
            LineCollection(net.lanes, colors=style.LANE_COLOR, linewidths=style.LANE_WIDTH)
        )
        for name, (x, y) in fleet.depots.items():
            ax.plot(x, y, "s", color=style.DEPOT_COLOR, ms=8, mfc="white", mew=1.8, zorder=6)
            ax.annotate(name, (x, y), xytext=(5, 5), textcoords="offset points", **style.text())
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
        s = fleet.summary
        fig.text(
            0.77,
            0.93,
            f"{s.get('scenario')} · seed {s.get('seed')}\n{s.get('cars')} ride-share cars, "
            f"{s.get('drones')} drones at {s.get('depots')} depots\n{s.get('orders')} orders: "
            f"{s.get('delivered')} delivered, {s.get('battery_failures')} battery failures",
            va="top",
            **style.text(),
        )
        self.clock = fig.text(0.77, 0.70, "", va="top", **style.text(fontsize=style.TITLE_SIZE))
        from matplotlib.lines import Line2D

        def key(marker: str, color: str, label: str) -> Line2D:
            return Line2D([], [], ls="", marker=marker, color=color, label=label)

        handles = [
            key("o", style.PHASE_COLORS[p], f"drone, {p}")
            for p in ("deciding", "committed", "landing", "aborting")
            if p in style.PHASE_COLORS
        ]
        handles += [key("D", style.CAR_COLOR, "a mission's car")]
        handles += [key("P", c, f"destination, {k}") for k, c in _ORDER_STATE_COLORS.items()]
        handles += [key("s", style.DEPOT_COLOR, "depot")]
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.765, 0.55), frameon=False)
        self.trails = LineCollection([], colors=style.UAS_COLOR, linewidths=0.8, alpha=0.5)
        ax.add_collection(self.trails)
        self.drones = ax.scatter([], [], s=22, zorder=8, edgecolors="white", linewidths=0.5)
        self.cars = ax.scatter([], [], s=14, marker="D", color=style.CAR_COLOR, zorder=7)
        self.destinations = ax.scatter([], [], s=22, marker="P", zorder=5)
        self.animated = [self.trails, self.destinations, self.cars, self.drones, self.clock]
        for a in self.animated:
            a.set_animated(True)
        fig.canvas.draw()
        self._background = fig.canvas.copy_from_bbox(fig.bbox)
        tracks = fleet.tracks.sort_values(["time_s", "drone"])
        self.times = fleet.times
        self._at = {t: g for t, g in tracks.groupby("time_s", sort=True)}
        self._air = tracks[~tracks["phase"].isin(GROUND)]
        o = fleet.orders
        self._orders = (
            o[["destination_x_m", "destination_y_m"]].to_numpy(float),
            o["release_time_s"].to_numpy(float),
            o["drop_time_s"].to_numpy(float),
            o["delivery_time_s"].to_numpy(float),
        )

    def update(self, i: int) -> None:
        t = float(self.times[i])
        now = self._at[t]
        up = now[~now["phase"].isin(GROUND)]
        self.drones.set_offsets(up[["x_m", "y_m"]].to_numpy(float).reshape(-1, 2))
        self.drones.set_color([style.PHASE_COLORS.get(p, style.UAS_COLOR) for p in up["phase"]])
        flying = set(up["drone"])
        recent = self._air[(self._air["time_s"] <= t) & (self._air["time_s"] >= t - _TRAIL_S)]
        self.trails.set_segments(
            [
                g[["x_m", "y_m"]].to_numpy(float)
                for (drone, _), g in recent.groupby(["drone", "order_id"])
                if len(g) > 1 and drone in flying
            ]
        )
        cars = [xy for c in self.fleet.cars() if (xy := c.at(t)) is not None]
        self.cars.set_offsets(np.asarray(cars, float).reshape(-1, 2))
        xy, released, dropped, delivered = self._orders
        seen = released <= t
        # (NaN times compare False: an order never dropped stays "waiting")
        state = np.where(delivered <= t, "delivered", np.where(dropped <= t, "on a car", "waiting"))
        colors = [_ORDER_STATE_COLORS[k] for k in state[seen]]
        self.destinations.set_offsets(xy[seen].reshape(-1, 2))
        self.destinations.set_color(colors)
        self.clock.set_text(
            f"fleet time {t:6.0f} s\n{len(up)} drones airborne\n"
            f"{int((delivered <= t).sum())} delivered, {int(((dropped <= t) & ~(delivered <= t)).sum())}"
            " on cars"
        )

    def frame(self, i: int) -> memoryview:
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        self.update(i)
        for a in self.animated:
            if a is self.clock:
                self.fig.draw_artist(a)
            else:
                a.axes.draw_artist(a)
        return canvas.buffer_rgba()

    def __len__(self) -> int:
        return len(self.times)


_ORDER_STATE_COLORS = {"waiting": "#9467bd", "on a car": "#ff7f0e", "delivered": "#2ca02c"}
