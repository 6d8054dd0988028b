"""Planners behind one small interface: the inspection RRT*, and the baselines."""
