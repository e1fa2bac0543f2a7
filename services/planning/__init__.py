"""Planning service: occupancy from Gaussians and observations, Fast Marching paths, frontier
exploration and the driving loop (paper §3.5, §3.2.1).

Pure logic (no Zenoh): :mod:`~services.planning.occupancy` (bird's-eye free / occupied / unknown,
floor estimation, inflation, 3-D line of sight), :mod:`~services.planning.planner` (paths and object
viewpoints), :mod:`~services.planning.controller` (per-step velocity commands),
:mod:`~services.planning.navigation` (plan, follow, replan, face, stop),
:mod:`~services.planning.exploration` (frontiers and the exploration loop),
:mod:`~services.planning.maps` (occupancy of a map directory, cached),
:mod:`~services.planning.render` (top-down PNG). Wiring: :mod:`~services.planning.node`; command
line: :mod:`~services.planning.cli` (``gsm plan``). Exploring a simulated home (``gsm plan explore``) and
the benchmark (``gsm plan bench``) use the simulator, so they live with the evaluation
(:mod:`services.eval.simexplore`, :mod:`services.eval.planning_bench`). Grid types and Fast Marching helpers shared with
the simulator live in :mod:`shared.grid`.
"""
