"""Adapter from the closed loop's time windows to the flight-log writer (MCAP, ROS 2 messages)."""

from __future__ import annotations

from tunnelreport import messages as M
from tunnelreport.sim.closed_loop import Window


class LogSink:
    """Writes each window: bulk odometry / range / command arrays, then the other messages."""

    def __init__(self, writer, rangefinder_spec):
        self.w = writer
        self.rf = rangefinder_spec

    def write_window(self, win: Window) -> None:
        w = self.w
        for m in win.other:
            if isinstance(m, M.TFMessage):
                w.write(m, log_time_ns=max(0, win.t0_ns))
        if len(win.odom_stamps):
            w.write_odometry_batch("/odometry", win.odom_stamps, win.odom_pos, win.odom_quat, win.odom_lin,
                                   win.odom_ang, "odom", "base_link")
            w.write_odometry_batch("/ground_truth/odometry", win.odom_stamps, win.gt_pos, win.gt_quat,
                                   win.gt_lin, win.gt_ang, "map", "base_link")
        if len(win.range_stamps):
            w.write_range_batch("/range", win.range_stamps, win.ranges, self.rf.min_range_m, self.rf.max_range_m,
                                self.rf.field_of_view_rad)
        if len(win.cmd_stamps):
            c = win.cmds
            w.write_attitude_command_batch("/control/command", win.cmd_stamps, c[:, 0], c[:, 1], c[:, 2], c[:, 3])
        for m in win.other:
            if not isinstance(m, M.TFMessage):
                w.write(m)
