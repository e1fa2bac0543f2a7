"""The localization service: where a goal image was taken and where its object is, in a lifted Gaussian map.

Pure logic (no Zenoh): :mod:`.global_scoring`, :mod:`.rays`, :mod:`.scorer`, :mod:`.train`, :mod:`.pose`
(the research core); :mod:`.interface` (``Localizer``, ``Estimate``); the stages :mod:`.selection`,
:mod:`.pose_stages`, :mod:`.target` over :mod:`.raypass` (the map's scorer) and :mod:`.candidates`,
composed by :mod:`.localizer` from the one method table of :mod:`.methods` (the paper's ablations and
the peers); :mod:`.peers` (GaussNav-style matching), :mod:`.retrieval` (the retrieval floor), :mod:`.mapstate` (per-map
state, artifacts and fine-tuning), :mod:`.service` (maps, readiness, typed errors, background
training, score pictures). :mod:`.node` is the Zenoh wiring, :mod:`.cli` the ``gsm map train`` /
``gsm localize`` commands; the benchmarks live with the evaluation (``services.eval``).

>>> from services.localization.service import LocalizationService
>>> svc, mid = LocalizationService.for_map_dir("maps/home")
>>> est = svc.localize(mid, goal_rgb, category="chair", method="gauscoremap")
>>> est.world_from_camera, est.target_position, est.region_id, est.confidence
"""
