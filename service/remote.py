"""``rff remote``: the service's HTTP API from the command line, for people who do not write Python.

    rff remote datasets upload teleop.npz --name teleop --env-id halfcheetah
    rff remote datasets export teleop --out now.npz                   the current content (purged IDs absent)
    rff remote request operator-7/run-2 --reason "GDPR Art. 17"       prints the request ID and its jobs
    rff remote status REQUEST_ID --watch                              a live progress line until a final status
    rff remote certificate REQUEST_ID --out cert.json                 the verifiable certificate
    rff remote log-key --out log.pub                                  the log's verifier key (compare out of band)
    rff remote verify-certificate cert.json --public-key log.pub      offline, no server (service.ledger)
    rff remote trajectory operator-7/run-2                            "where is this ID?"

The server and the API key come from ``--url`` / ``--key`` or the environment (``RFF_URL``, ``RFF_API_KEY``).
Every command but ``verify-certificate`` talks only HTTP through ``httpx``; ``verify-certificate`` is the
offline verifier of ``rff verify-certificate`` (it needs no server). A refused call prints the RFC 9457
problem as ``title: detail`` with its ``type`` and exits 1 (2 for a client-side error such as an unreadable
file or an unreachable server).

``status --watch`` polls ``GET /v1/deletion-requests/{id}`` and each of its jobs with ``If-None-Match`` (the
API answers 304 when nothing changed), waits what ``Retry-After`` asks between polls (and after a 429), and
ends at a final status: exit 0 for ``succeeded``, 1 for ``failed``, ``cancelled``, ``partially_succeeded`` and
``needs_attention`` (a person must decide: ``POST /v1/jobs/{id}/decision``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from email.utils import parsedate_to_datetime
from pathlib import Path
from typing import Any, TextIO
from urllib.parse import quote

import httpx

__all__ = ["FINAL_STATUSES", "Remote", "RemoteError", "add_remote_command", "describe_problem"]

FINAL_STATUSES = frozenset({"succeeded", "failed", "cancelled", "partially_succeeded", "needs_attention"})
"""Deletion-request statuses after which nothing changes without a person (needs_attention waits for one)."""

_FORMATS = {".npz": "npz", ".hdf5": "hdf5", ".h5": "hdf5", ".zip": "native", ".tar": "native", ".tgz": "native",
            ".gz": "native"}


class RemoteError(Exception):
    """A call the server refused (``problem`` holds its RFC 9457 body) or could not be made at all."""

    def __init__(self, message: str, *, status: int | None = None, problem: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.problem = problem


def describe_problem(response: httpx.Response) -> RemoteError:
    """The refused answer as ``title: detail`` (``[type, HTTP status]``) plus the per-field errors of a 422."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        text = response.text.strip()[:500] or response.reason_phrase
        return RemoteError(f"HTTP {response.status_code}: {text}", status=response.status_code)
    title = body.get("title") or response.reason_phrase
    detail = body.get("detail")
    lines = [f"{title}: {detail}" if detail else str(title),
             f"  [type {body.get('type', 'about:blank')}, HTTP {body.get('status', response.status_code)}]"]
    for err in body.get("errors") or []:
        if isinstance(err, dict):  # service.problems: field, location, message (FastAPI's own: loc, msg)
            where = err.get("field") or ".".join(str(p) for p in err.get("location") or err.get("loc") or [])
            lines.append(f"  - {where or err.get('pointer', '')}: {err.get('message') or err.get('msg') or err}")
    return RemoteError("\n".join(lines), status=response.status_code, problem=body)


def _retry_after_s(response: httpx.Response) -> float | None:
    """``Retry-After`` as seconds (delta-seconds or an HTTP date, RFC 9110 §10.2.3); None when absent or bad."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):
        return None


class Remote:
    """An API client: bearer key, problem-aware errors, and a per-URL ETag cache for conditional GETs.

    ``get_json(path, conditional=True)`` sends the last ETag seen for ``path`` in ``If-None-Match``; a 304
    returns the cached body. ``not_modified`` counts the 304s, ``last_retry_after`` keeps the last
    ``Retry-After`` the server sent (seconds)."""

    def __init__(self, url: str, key: str | None, *, timeout_s: float = 60.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        headers = {"Accept": "application/json, application/problem+json", "User-Agent": "rff-remote"}
        if key:
            headers["Authorization"] = f"Bearer {key}"
        self._client = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s,
                                    transport=transport)
        self._etags: dict[str, tuple[str, Any]] = {}
        self.not_modified = 0
        self.polls = 0
        self.last_retry_after: float | None = None

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> Remote:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, path: str, *, max_429_waits: int = 5, **kwargs: Any) -> httpx.Response:
        """One call; a 429 is retried after its Retry-After (a few times); any other 4xx/5xx raises."""
        for _ in range(max_429_waits + 1):
            try:
                response = self._client.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                raise RemoteError(f"cannot reach {self._client.base_url}: {exc}") from exc
            self.last_retry_after = _retry_after_s(response)
            if response.status_code != 429:
                break
            time.sleep(self.last_retry_after if self.last_retry_after is not None else 1.0)
        if response.status_code >= 400:
            raise describe_problem(response)
        return response

    def get_json(self, path: str, *, conditional: bool = False) -> Any:
        headers = {}
        cached = self._etags.get(path) if conditional else None
        if cached is not None:
            headers["If-None-Match"] = cached[0]
        self.polls += 1
        response = self.request("GET", path, headers=headers)
        if response.status_code == 304 and cached is not None:
            self.not_modified += 1
            return cached[1]
        body = response.json()
        if conditional and "etag" in response.headers:
            self._etags[path] = (response.headers["etag"], body)
        return body

    def download(self, path: str, out: Path, *, max_429_waits: int = 5) -> httpx.Headers:
        """GET ``path`` streamed into the file ``out``, written beside it and renamed at the end (a broken transfer
        leaves no partial file); a 429 waits as :meth:`request` does; a refusal raises. Returns the headers."""
        headers = {"Accept": "application/octet-stream, application/problem+json"}
        for _ in range(max_429_waits + 1):
            try:
                with self._client.stream("GET", path, headers=headers) as response:
                    self.last_retry_after = _retry_after_s(response)
                    if response.status_code != 429:
                        if response.status_code >= 400:
                            response.read()
                            raise describe_problem(response)
                        _save_stream(response, out)
                        return response.headers
            except httpx.HTTPError as exc:
                raise RemoteError(f"cannot download {path} from {self._client.base_url}: {exc}") from exc
            time.sleep(self.last_retry_after if self.last_retry_after is not None else 1.0)
        raise RemoteError(f"{path}: still rate limited after {max_429_waits} waits", status=429)

    def post_json(self, path: str, body: dict[str, Any], headers: dict[str, str] | None = None) -> Any:
        return self.request("POST", path, json=body, headers=headers or {}).json()


def _save_stream(response: httpx.Response, out: Path) -> None:
    partial = out.with_name(f".{out.name}.partial")
    try:
        with partial.open("wb") as fh:
            for chunk in response.iter_bytes():
                fh.write(chunk)
        os.replace(partial, out)
    except OSError as exc:
        raise RemoteError(f"cannot write {out}: {exc}") from exc
    finally:
        partial.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------ commands
def _emit(args: argparse.Namespace, data: Any, text: str) -> None:
    print(json.dumps(data, indent=2, default=str) if args.json else text)


def _cmd_request(remote: Remote, args: argparse.Namespace) -> int:
    body: dict[str, Any] = {"trajectory_ids": args.trajectory_ids, "reason": args.reason}
    if args.model:
        body["model_id"] = args.model
    if args.dataset:
        body["dataset_id"] = args.dataset
    if args.method:
        body["method"] = args.method
    if args.config:
        try:
            body["method_config"] = json.loads(args.config)
        except ValueError as exc:
            raise RemoteError(f"--config is not JSON: {exc}") from exc
    if args.callback_url:
        body["status_callback_urls"] = args.callback_url
    headers = {"Idempotency-Key": args.idempotency_key} if args.idempotency_key else {}
    accepted = remote.post_json("/v1/deletion-requests", body, headers)
    if args.quiet:
        print(accepted["request_id"])
        return 0
    lines = [f"request {accepted['request_id']} {accepted['status']} "
             f"({accepted['num_trajectories']} trajectories)"]
    lines += [f"job {j['id']} {j['kind']} {j['status']}" for j in accepted.get("jobs", [])]
    if accepted.get("trajectories_not_held_count"):
        lines.append(f"{accepted['trajectories_not_held_count']} held in data no model is trained on: purged "
                     "directly")
    if accepted.get("status_callback_secret"):
        lines.append(f"callback secret {accepted['status_callback_secret']}")
    _emit(args, accepted, "\n".join(lines))
    return 0


def _exit_code(status: str) -> int:
    return 1 if status in FINAL_STATUSES - {"succeeded"} else 0


def _bar(fraction: float, width: int = 24) -> str:
    filled = round(max(0.0, min(1.0, fraction)) * width)
    return "[" + "#" * filled + "-" * (width - filled) + f"] {100 * fraction:5.1f}%"


def _progress_line(request: dict[str, Any], jobs: list[dict[str, Any]]) -> str:
    fraction = sum(1.0 if j["status"] in ("succeeded", "merged") else float(j.get("progress") or 0.0)
                   for j in jobs) / len(jobs) if jobs else (1.0 if request["status"] == "succeeded" else 0.0)
    counts = ", ".join(f"{n} {s}" for s, n in sorted(request.get("job_counts", {}).items()) if n)
    running = [j for j in jobs if j["status"] == "running"]
    extra = ""
    if running:
        job = running[0]
        extra = f"  phase {job.get('phase')}" + (f", eta {job['eta_s']:.0f}s" if job.get("eta_s") is not None
                                                  else "")
    return f"{request['id']} {request['status']:<10} {_bar(fraction)}  jobs: {counts or 'none'}{extra}"


def watch(remote: Remote, request_id: str, *, interval_s: float = 2.0, timeout_s: float | None = None,
          out: TextIO = sys.stderr, sleep: Callable[[float], None] = time.sleep) -> dict[str, Any]:
    """Poll the request and its jobs (conditional GETs) until a final status; one progress line per change
    (rewritten in place on a terminal). Returns the final request."""
    tty = out.isatty()
    last = ""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        request = remote.get_json(f"/v1/deletion-requests/{request_id}", conditional=True)
        wait = remote.last_retry_after
        jobs = []
        for ref in request.get("jobs", []):
            jobs.append(remote.get_json(f"/v1/jobs/{ref['id']}", conditional=True))
            if remote.last_retry_after is not None:
                wait = max(wait or 0.0, remote.last_retry_after)
        line = _progress_line(request, jobs)
        if line != last:
            out.write(("\r\x1b[2K" if tty else "") + line + ("" if tty else "\n"))
            out.flush()
            last = line
        if request["status"] in FINAL_STATUSES:
            if tty:
                out.write("\n")
            out.write(f"{request['status']} after {remote.polls} polls ({remote.not_modified} answered 304 Not "
                      "Modified)\n")
            return request
        if deadline is not None and time.monotonic() > deadline:
            raise RemoteError(f"request {request_id} is still {request['status']} after {timeout_s:.0f}s")
        sleep(wait if wait is not None else interval_s)


def _cmd_status(remote: Remote, args: argparse.Namespace) -> int:
    if args.watch:
        request = watch(remote, args.request_id, interval_s=args.interval, timeout_s=args.timeout)
    else:
        request = remote.get_json(f"/v1/deletion-requests/{args.request_id}")
    lines = [f"request {request['id']} {request['status']}"]
    lines += [f"job {j['id']} {j['kind']} {j['status']}" for j in request.get("jobs", [])]
    for item in request.get("attention", []):
        lines.append(f"needs attention: job {item.get('job_id')}: {item.get('reason')} {item.get('detail', '')}")
    _emit(args, request, "\n".join(lines))
    return _exit_code(request["status"])


def _cmd_certificate(remote: Remote, args: argparse.Namespace) -> int:
    summary = remote.get_json(f"/v1/deletion-requests/{args.request_id}/certificate")
    certs = summary["certificates"]
    if args.out:
        out = Path(args.out)
        for k, cert in enumerate(certs):
            doc = remote.get_json(cert["verifiable"])
            path = out if k == 0 else out.with_name(f"{out.stem}-{k + 1}{out.suffix}")
            path.write_text(json.dumps(doc, indent=2) + "\n")
            print(f"wrote {path} (certificate {cert['id']}, job {cert['job_id']})")
    elif args.json:
        print(json.dumps(summary, indent=2))
    else:
        for cert in certs:
            print(f"certificate {cert['id']} job {cert['job_id']} audit #{cert['audit_seq']} "
                  f"sha256 {cert['body_sha256']}  ({cert['verifiable']})")
        for job in summary.get("pending_jobs", []):
            print(f"pending: job {job['id']} {job['status']}")
    if not summary["complete"]:
        print(f"request {args.request_id}: certificate incomplete ({len(summary.get('pending_jobs', []))} job(s) "
              "without one)", file=sys.stderr)
        return 1
    return 0


def _cmd_log_key(remote: Remote, args: argparse.Namespace) -> int:
    key = remote.request("GET", "/.well-known/rff-log-key").text.strip()
    if args.out:
        Path(args.out).write_text(key + "\n")
        print(f"wrote {args.out} (key {key.rsplit('+', 1)[0]}: compare it with the one your operator published "
              "before trusting it)")
    else:
        print(key)
    return 0


def _cmd_trajectory(remote: Remote, args: argparse.Namespace) -> int:
    print(json.dumps(remote.get_json(f"/v1/trajectories/{quote(args.trajectory_id, safe='/')}"), indent=2))
    return 0


def _cmd_datasets_upload(remote: Remote, args: argparse.Namespace) -> int:
    path = Path(args.file)
    fmt = args.format or _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise RemoteError(f"cannot tell the format of {path.name}: give --format (npz, hdf5, native, minari)")
    data = {"format": fmt, "name": args.name}
    if args.env_id:
        data["env_id"] = args.env_id
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise RemoteError(f"cannot read {path}: {exc}") from exc
    with fh:
        created = remote.request("POST", "/v1/datasets", data=data,
                                 files={"file": (path.name, fh, "application/octet-stream")}).json()
    version = created.get("latest_version") or {}
    _emit(args, created, f"dataset {created['id']} {created['name']} version {version.get('version')} "
                         f"({version.get('num_trajectories', '?')} trajectories, id {version.get('id')})")
    return 0


def _cmd_datasets_list(remote: Remote, args: argparse.Namespace) -> int:
    items, token = [], None
    while True:
        page = remote.get_json("/v1/datasets" + (f"?page_token={quote(token)}" if token else ""))
        items += page["items"]
        token = page.get("next_page_token")
        if not token:
            break
    _emit(args, items, "\n".join(f"{d['id']} {d['name']}" for d in items) or "no datasets")
    return 0


def _dataset_id(remote: Remote, ref: str) -> str:
    """The ID of the tenant's dataset named ``ref`` (names are unique per tenant), else ``ref`` taken as an ID."""
    token = None
    while True:
        page = remote.get_json("/v1/datasets" + (f"?page_token={quote(token)}" if token else ""))
        for item in page["items"]:
            if item["name"] == ref:
                return str(item["id"])
        token = page.get("next_page_token")
        if not token:
            return ref


def _cmd_datasets_export(remote: Remote, args: argparse.Namespace) -> int:
    dataset_id = _dataset_id(remote, args.dataset)
    out = Path(args.out)
    headers = remote.download(f"/v1/datasets/{quote(dataset_id, safe='')}/export", out)
    info = {"dataset_id": dataset_id, "dataset_version_id": headers.get("x-rff-dataset-version-id"),
            "version": headers.get("x-rff-dataset-version"), "trajectories": headers.get("x-rff-trajectories"),
            "file": str(out), "bytes": out.stat().st_size}
    _emit(args, info, f"dataset {dataset_id} version {info['version']} ({info['trajectories']} trajectories) "
                      f"exported to {out} ({info['bytes']} bytes)")
    return 0


def _cmd_verify_certificate(args: argparse.Namespace) -> int:
    from service.serve import _cmd_verify_certificate

    return _cmd_verify_certificate(argparse.Namespace(certificate=args.certificate, public_key=args.public_key,
                                                      origin=args.origin, earlier_checkpoint=None,
                                                      consistency_proof=None))


def _run(handler: Callable[[Remote, argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        url = args.url or os.environ.get("RFF_URL")
        if not url:
            print("rff remote: give --url or set RFF_URL (e.g. http://127.0.0.1:8000)", file=sys.stderr)
            return 2
        key = args.key or os.environ.get("RFF_API_KEY")
        try:
            with Remote(url, key) as remote:
                return handler(remote, args)
        except RemoteError as exc:
            print(f"rff remote: {exc}", file=sys.stderr)
            return 1 if exc.status is not None else 2
    return run


def add_remote_command(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds ``rff remote`` and its subcommands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--url", help="the service (default: RFF_URL)")
    common.add_argument("--key", help="the API key (default: RFF_API_KEY)")
    common.add_argument("--json", action="store_true", help="print the API's JSON instead of a summary")
    remote = sub.add_parser("remote", help="the service's API from the command line (RFF_URL, RFF_API_KEY)")
    rsub = remote.add_subparsers(dest="remote_command", required=True)

    p = rsub.add_parser("request", parents=[common], help="ask for trajectories to be forgotten")
    p.add_argument("trajectory_ids", nargs="+", metavar="TRAJECTORY_ID")
    p.add_argument("--reason", required=True, help="why (e.g. the legal basis); hashed in the audit log")
    p.add_argument("--model", help="only this model (default: every model trained on them)")
    p.add_argument("--dataset", help="look the IDs up in this dataset only")
    p.add_argument("--method", help="unlearning method (default: the server's, rff)")
    p.add_argument("--config", help="method config overrides, a JSON object")
    p.add_argument("--callback-url", action="append", help="a signed status callback (https), repeatable")
    p.add_argument("--idempotency-key", help="send it again with the same key: the same request, not a new one")
    p.add_argument("--quiet", "-q", action="store_true", help="print only the request ID")
    p.set_defaults(func=_run(_cmd_request))

    p = rsub.add_parser("status", parents=[common], help="a request's status; --watch until it is final "
                                                         "(exit 0 succeeded, 1 otherwise)")
    p.add_argument("request_id")
    p.add_argument("--watch", "-w", action="store_true", help="poll (conditional GETs) until a final status")
    p.add_argument("--interval", type=float, default=2.0, help="seconds between polls when the server sends no "
                                                               "Retry-After")
    p.add_argument("--timeout", type=float, default=None, help="give up after this many seconds (exit 2)")
    p.set_defaults(func=_run(_cmd_status))

    p = rsub.add_parser("certificate", parents=[common], help="a request's certificates; --out writes the "
                                                              "verifiable document")
    p.add_argument("request_id")
    p.add_argument("--out", help="write the verifiable certificate here (several: FILE, FILE-2, ...)")
    p.set_defaults(func=_run(_cmd_certificate))

    p = rsub.add_parser("log-key", parents=[common], help="the log's verifier key the server publishes")
    p.add_argument("--out", help="write it to this file")
    p.set_defaults(func=_run(_cmd_log_key))

    p = rsub.add_parser("verify-certificate", help="check a certificate offline (no server)")
    p.add_argument("certificate", help="the verifiable certificate (JSON), e.g. from 'rff remote certificate --out'")
    p.add_argument("--public-key", required=True, help="the log's verifier key or a file holding it")
    p.add_argument("--origin", help="the log origin the checkpoint must name")
    p.set_defaults(func=_cmd_verify_certificate)

    p = rsub.add_parser("trajectory", parents=[common], help="where a trajectory ID is, was and what removed it")
    p.add_argument("trajectory_id")
    p.set_defaults(func=_run(_cmd_trajectory))

    datasets = rsub.add_parser("datasets", help="upload, list and export datasets")
    dsub = datasets.add_subparsers(dest="datasets_command", required=True)
    p = dsub.add_parser("upload", parents=[common], help="upload a dataset file (version 1)")
    p.add_argument("file")
    p.add_argument("--name", required=True)
    p.add_argument("--env-id", help="the task suite (hopper, halfcheetah, ...) when the file names none")
    p.add_argument("--format", choices=sorted(set(_FORMATS.values()) | {"minari"}),
                   help="default: from the file's extension")
    p.set_defaults(func=_run(_cmd_datasets_upload))
    p = dsub.add_parser("list", parents=[common], help="the tenant's datasets")
    p.set_defaults(func=_run(_cmd_datasets_list))
    p = dsub.add_parser("export", parents=[common], help="download a dataset's current content (purged "
                                                         "trajectories absent) as one NPZ that upload takes back")
    p.add_argument("dataset", metavar="DATASET", help="the dataset's name or ID")
    p.add_argument("--out", required=True, help="the file to write (.npz)")
    p.set_defaults(func=_run(_cmd_datasets_export))
