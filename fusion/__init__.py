"""Fusion of wheel odometry with any exteroceptive odometry: noise models, the iSAM2
smoother, slip detection and metrics. Knows nothing about cameras or images; imports only
``visiodometry.core`` (its shared types, such as the trajectory, live there).

Modules: ``steps`` (exteroceptive motion steps), ``wheels`` (wheel odometry and its noise
model), ``smoother`` (fixed-lag and full iSAM2) with ``chain`` (the chain's algebra beside
iSAM2) and ``full_graph`` (the full graph, batch Levenberg-Marquardt), ``slip`` (the slip
detector) with ``slip_measure`` (per-step slip), ``slip_intervals`` and ``slip_table``,
``fuse`` (the streaming :class:`visiodometry.fusion.fuse.Fuser` wiring them together),
``metrics``, ``stats`` (chi-square in closed form).
"""
