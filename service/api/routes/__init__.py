"""One router per resource: api_keys, tenant (the caller's settings), datasets, models (and model versions),
deletion_requests, jobs, audit, trajectories ("where is this ID?"), and the unversioned operational endpoints in
health."""
