"""``mav-gs warm-cache``: compile every numba kernel once (each built-in controller; fixed target,
evader, cooperative;
the batch evaluator, the single-episode driver, and the swarm's vehicle, autopilot and target
processes via ``mav-swarm warm``) so later commands and vehicle processes start in well under a
second. CI runs it once before the tests."""

import time

from sitl.cli_help import FORMATTER, examples


def _warm(args) -> int:
    import numpy as np

    from evolve.evaluator import BatchEvaluator
    from maps.loader import load_map
    from sitl.geometry import build_grid
    from sitl.scenario import default_starts
    from sitl.world import Episode

    t0 = time.perf_counter()
    m = load_map("plain")
    from autopilot.controller import BUILT_IN

    for name in BUILT_IN:  # one episode kernel per controller
        for coop, div in ((False, None), (False, 3.0), (True, None), (True, 3.0)):
            ev = BatchEvaluator(m, cooperative=coop, evader_divisor=div, controller=name)
            ev.evaluate(
                np.zeros((1, ev.layout.genome_length)), np.arange(2, dtype=np.uint64), trace_episodes=[0]
            )
    ep = Episode(build_grid(m), 0, (300.0, 300.0), default_starts(m), evader_divisor=3.0)
    ep.sonar_cm(0)
    ep.step([0.0] * 4, [False] * 4)
    print(f"numba kernels of the batch world compiled and cached in {time.perf_counter() - t0:.1f} s")
    from sitl.swarm import cmd_warm as warm_swarm  # vehicles, autopilots and the target process

    return warm_swarm(args)


def register(sub) -> None:
    p = sub.add_parser(
        "warm-cache",
        help="compile and cache the numba kernels",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples("mav-gs warm-cache      # once after installing"),
    )
    p.set_defaults(func=_warm)
