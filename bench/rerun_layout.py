"""The live view's blueprint and the entities it draws once per run (series styles, limit lines).

Three columns that read at 1600x1000 and 1920x1080: the flap angle over a tab set of the other time
series (i_q first); the phase plane over the backlash loop, each showing the whole trajectory so
far; the verdict over the events. The time panel starts collapsed, the side panels hidden.
"""

from __future__ import annotations

import numpy as np

from .rerun_view import Line, ViewPlan, XYPlot

TIMELINE = "device_time"
BLUE, ORANGE, GREEN, GREY = (31, 119, 180), (255, 127, 14), (44, 160, 44), (120, 120, 120)
PURPLE, BROWN, RED = (148, 103, 189), (140, 86, 75), (214, 39, 40)
TRAJECTORY = (230, 85, 13)  # the x-y trajectories: a colour the screenshot test looks for
LINE_COLOURS = {"target": (120, 200, 120), "limit": (214, 39, 40), "soft": (120, 20, 20)}


def series(controller_terms: tuple[str, str]) -> dict[str, tuple[str, tuple]]:
    """Entity path -> (legend name with unit, colour) of every time series."""
    a, b = controller_terms  # frame D names them with their unit (s1_rad, omega_ref_rad_s); ctrl_a, ctrl_b if unknown
    return {
        "/flap/theta_s": ("θs, rad", BLUE), "/flap/theta_s_ref": ("θs*, rad", (40, 40, 40)),
        "/error/tracking": ("e = θs* − θs, rad", BLUE),
        "/current/i_q": ("i_q, A", BLUE), "/current/i_q_ref": ("i_q*, A", ORANGE), "/current/i_d": ("i_d, A", GREEN),
        "/voltage/u_q": ("u_q, V", BLUE), "/voltage/u_d": ("u_d, V", GREEN),
        f"/controller/{a}": (a, PURPLE), f"/controller/{b}": (b, BROWN),
        "/load/torque_cmd": ("load torque command, N·m", GREY), "/load/torque_meas": ("load torque measured, N·m", BLUE),
        "/backlash/delta": ("θ/η − θs, rad", BLUE),
    }


def blueprint(plan: ViewPlan, controller_terms):
    import rerun.blueprint as rrb

    a, b = controller_terms
    link = rrb.TimeAxis(link="LinkToGlobal")

    def plot(origin: str, name: str, corner: str = "RightBottom"):
        return rrb.TimeSeriesView(origin=origin, name=name, axis_x=link, plot_legend=rrb.PlotLegend(corner=corner))

    tabs = [plot("/current", "current i_q, i_q*, i_d", "RightTop"), plot("/error", "tracking error"),
            plot("/voltage", "voltage u_q, u_d"), plot("/controller", f"controller terms {a}, {b}")]
    if plan.has_load:
        tabs.append(plot("/load", "load torque"))
    tabs.append(plot("/backlash/delta", "backlash θ/η − θs over time"))
    all_time = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                    end=rrb.TimeRangeBoundary.cursor_relative())
    up = rrb.SpatialInformation.from_fields(axes=["Right", "Up", "Back"])  # y up, as in a plot

    def xy(origin: str, name: str, p: XYPlot):
        return rrb.Spatial2DView(origin=origin, name=name, time_ranges=[all_time], spatial_information=up,
                                 rulers=rrb.Rulers(visible=True, name_x=p.x.label, name_y=p.y.label),
                                 background=rrb.Background(kind="SolidColor", color=[255, 255, 255]))

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(plot("/flap", "flap angle θs against θs*"), rrb.Tabs(*tabs, active_tab=0), row_shares=[1.15, 1]),
            rrb.Vertical(xy("/phase_plane", "phase plane: ė against e = θs* − θs", plan.phase),
                         xy("/backlash_loop", "backlash loop: δ = θ/η − θs against θs", plan.loop)),
            rrb.Vertical(rrb.TextDocumentView(origin="/verdict", name="verdict"),
                         rrb.TextLogView(origin="/events", name="events",
                                         columns=rrb.TextLogColumns(timeline_columns=[TIMELINE],
                                                                    text_log_columns=["loglevel", "body"])),
                         row_shares=[1.3, 1]),
            column_shares=[4.0, 3.0, 3.0],
        ),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        rrb.BlueprintPanel(state="hidden"),
        rrb.SelectionPanel(state="hidden"),
    )


def log_static(rec, plan: ViewPlan, controller_terms, duration_s: float) -> None:
    """Series names and colours, limit lines across the run, the x-y plots' limits: once, before any sample."""
    import rerun as rr

    for path, (name, colour) in series(controller_terms).items():
        if path.startswith("/load/") and not plan.has_load:
            continue
        rec.log(path, rr.SeriesLines(names=name, colors=[colour], widths=1.5), static=True)
    for origin, lines in (("/flap", plan.flap_lines), ("/error", plan.error_lines), ("/current", plan.current_lines),
                          ("/voltage", plan.voltage_lines), ("/load", plan.load_lines if plan.has_load else ())):
        _time_lines(rec, origin, lines, duration_s)
    _xy_lines(rec, "/phase_plane", plan.phase)
    _xy_lines(rec, "/backlash_loop", plan.loop)


def _time_lines(rec, origin: str, lines: tuple[Line, ...], duration_s: float) -> None:
    """Each line as two samples, at 0 and at the run's end: across the whole plot from the first sample."""
    import rerun as rr

    for i, line in enumerate(lines):
        path = f"{origin}/limits/{i}"
        # an unnamed line is the other half of a ± pair: same legend entry, shown once
        rec.log(path, rr.SeriesLines(names=line.name or lines[i - 1].name, colors=[LINE_COLOURS[line.kind]], widths=1.0),
                static=True)
        rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.array([0.0, duration_s]))],
                        columns=rr.Scalars.columns(scalars=np.full(2, line.value)), recording=rec)


def _xy_lines(rec, origin: str, p: XYPlot) -> None:
    import rerun as rr

    fx, fy = p.x.factor, p.y.factor
    (x0, x1), (y0, y1) = p.x_range, p.y_range
    strips, colours, labels = [], [], []
    for line in p.x_lines:
        strips.append([[line.value / fx, y0 / fy], [line.value / fx, y1 / fy]])
        colours.append(LINE_COLOURS[line.kind])
        labels.append(line.name)
    for line in p.y_lines:
        strips.append([[x0 / fx, line.value / fy], [x1 / fx, line.value / fy]])
        colours.append(LINE_COLOURS[line.kind])
        labels.append(line.name)
    # the expected extent as a faint frame: the axes are scaled to the trajectory from the first sample
    strips.append([[x0 / fx, y0 / fy], [x1 / fx, y0 / fy], [x1 / fx, y1 / fy], [x0 / fx, y1 / fy], [x0 / fx, y0 / fy]])
    colours.append((225, 225, 225))
    labels.append("")
    rec.log(f"{origin}/limits", rr.LineStrips2D(strips, colors=colours, labels=labels, radii=rr.Radius.ui_points(1.0),
                                                show_labels=False), static=True)
