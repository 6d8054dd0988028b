"""Control: the identified first-order vehicle model, the linear MPC and system identification.

- :mod:`tunnelreport.control.vehicle` -- plant (PAPER.md Table 2 loops + tilt-driven translation).
- :mod:`tunnelreport.control.mpc` -- linear MPC after ethz-asl/mav_control_rw (OSQP, heading frame).
- :mod:`tunnelreport.control.sysid` -- excitation schedules and first-order fits.
"""
