"""Notify: signed status callbacks (Standard Webhooks) of deletion requests.

::

    a job's status changes (worker results, failures, claims; API cancellation)
      └─ outbox.request_changed(job)            remembered on the session
           └─ before the commit: one webhook_events row per request whose status changed, one
              webhook_deliveries row per destination (the request's status_callback_urls, the tenant's
              webhook endpoints) — in the transaction that changed the status
    beat → rff.deliver_webhooks (short queue) → dispatch.dispatch_due
      └─ claim due deliveries, sign (signing), check the destination (destinations) and POST to the checked
         address; every attempt logged (webhook_attempts), failures retried with exponential back-off and jitter

Modules: :mod:`~service.notify.destinations` (the guard that keeps callbacks off internal hosts),
:mod:`~service.notify.signing` (secrets and signatures), :mod:`~service.notify.outbox` (events written with the
status change), :mod:`~service.notify.dispatch` (sending, retries, the delivery log).
"""
