"""Closed-loop driving in the synthetic world (`mvlad drive`): the world rebuilt from its log (world), the kinematic
tracker (tracker), the loop (loop), infraction detectors and the driving score (infractions), outputs (report)."""
