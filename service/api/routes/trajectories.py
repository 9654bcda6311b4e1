""""Where is this ID?": ``GET /v1/trajectories/{trajectory_id}`` across all the caller tenant's datasets.

One call answers a regulator's question about one trajectory ID: the datasets and versions that held it, the model
versions trained on it, the deletion requests naming it, the version that removed it from each model with the
certificate's verdict and evidence, and whether raw data (or weights trained on it) remains anywhere
(:mod:`service.erasure.whereabouts`). The lookup goes by keyed hash, so a purged ID (raw ID nulled) still answers;
``?by=id_key`` looks a keyed hash up instead (as a certificate or the audit log records it). An ID no dataset of
the caller's tenant ever held — another tenant's included — is a 404 problem.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from service.api.common import problems
from service.api.deps import Reader, SessionDep, StateDep
from service.api.routes.deletion_requests import overall_status
from service.api.schemas import TrajectoryWhereabouts
from service.erasure.whereabouts import find_rows, whereabouts
from service.problems import ProblemError

__all__ = ["router"]

router = APIRouter(prefix="/v1/trajectories", tags=["trajectories"])


@router.get("/{trajectory_id:path}", response_model=TrajectoryWhereabouts, operation_id="locateTrajectory",
            summary="Where is this ID? Every dataset, model version and deletion request that concerns it",
            responses=problems(401, 403, 404))
def locate_trajectory(
    principal: Reader, session: SessionDep, state: StateDep,
    trajectory_id: Annotated[str, Path(min_length=1, max_length=500, description="The trajectory's ID (may hold "
                                                                                "slashes), or with by=id_key its "
                                                                                "keyed hash.")],
    by: Annotated[Literal["id", "id_key"], Query(description="What the path names: the ID (default) or the "
                                                             "keyed hash of one dataset's copy.")] = "id",
) -> TrajectoryWhereabouts:
    rows = find_rows(session, state.settings, tenant_id=principal.tenant_id,
                     trajectory_id=trajectory_id if by == "id" else None,
                     id_key=trajectory_id if by == "id_key" else None)
    if not rows:
        what = "trajectory" if by == "id" else "keyed hash"
        raise ProblemError(404, "not-found", f"No dataset of this tenant ever held {what} {trajectory_id!r}.",
                           resource="trajectory", id=trajectory_id)
    return TrajectoryWhereabouts.model_validate(
        whereabouts(session, rows, trajectory_id=trajectory_id if by == "id" else None, status_of=overall_status))
