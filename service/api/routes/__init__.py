"""One router per resource: api_keys, datasets, models (and model versions), deletion_requests, jobs, audit, and
the unversioned operational endpoints in health."""
