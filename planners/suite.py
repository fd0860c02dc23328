"""One row of the planner's robustness suite (``benchmarks/bench_planner.py --suite``).

A module-level function of course file and options, so that Ray workers can run it
(:func:`quadrace_env.distributed.map_tasks`): it plans the course with the default options of
the given heading and method within a time budget, re-checks the lap at 1 kHz
(:func:`planners.references.check_reference`) and returns the row as plain data.
"""

from __future__ import annotations

import time

from planners.errors import PlannerError
from planners.planner import PlanOptions, plan
from planners.references import check_reference
from quadrace_env.course import load_course

__all__ = ["suite_row"]


def suite_row(course_file: str, name: str, heading: str, method: str, budget: float,
              path_variables: str = "tau") -> dict:
    """Plan ``course_file`` once; lap, wall time, real-time factor, convergence, re-check."""
    course = load_course(course_file)
    row = {"course": name, "heading": heading, "method": method, "gates": len(course.gates),
           "obstacles": len(course.obstacles), "path_variables": path_variables}
    t0 = time.perf_counter()
    try:
        r = plan(course, PlanOptions(heading=heading, method=method, time_budget=budget,
                                     path_variables=path_variables))
    except PlannerError as exc:
        row.update(wall_s=round(time.perf_counter() - t0, 2), status=f"failed ({exc.status})",
                   error=str(exc)[:300])
        return row
    wall = time.perf_counter() - t0
    check = check_reference(r.trajectory, course)
    row.update(lap_s=round(r.lap_time, 4), wall_s=round(wall, 2),
               rtf=round(wall / r.lap_time, 3), converged=r.converged,
               unconverged=[st.name for st in r.stages if not st.converged],
               recheck="passed" if check["passed"] else "FAILED", status="planned")
    return row
