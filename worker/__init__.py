"""The Celery worker of the unlearning service: thin tasks over a database-driven job lifecycle.

One idea per module::

    app.py          the consumer app (reliability settings, prefork signals, beat schedule)
    tasks.py        rff.run_job(job_id) and rff.sweep(): IDs in, plain functions called
    runner.py       the lifecycle of one delivery: claim → materialise → compute → results | failure
    claim.py        the claim transaction: idempotence, per-model serialisation, rebase, merge, lease
    lease.py        lease take / renew / heartbeat; LeaseLost
    progress.py     the throttled progress callback handed to rff_core.jobs
    results.py      the one-transaction result writing, purge hand-off, certificates
    certificate.py  the certificate body and its hash
    sweeper.py      lost messages and expired leases, recovered from the database
    specs.py        what a job row's config may say
    problems.py     the problem details a failed job carries

Torch is only ever imported inside a task, in the prefork child (see :mod:`worker.app`).
"""
