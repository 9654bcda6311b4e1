// RFF dashboard: the request page's live job rows. No framework; the page works without this script (it is then
// a snapshot). It polls the JSON at data-poll-url with If-None-Match (an unchanged answer is a 304 with no body),
// updates each job row in place, and once the request has finished fetches the page once more and swaps in its
// outcome section (verdict, evidence, certificate): no reload.
(function () {
  "use strict";
  var jobs = document.getElementById("jobs");
  if (!jobs || !jobs.dataset.pollUrl) { return; }
  var url = jobs.dataset.pollUrl;
  var every = Math.max(200, 1000 * parseFloat(jobs.dataset.pollS || "2"));
  var etag = null;
  var finished = ["pending", "running"].indexOf(jobs.dataset.status) < 0;
  var note = document.getElementById("live-note");

  function setText(el, text) { if (el && el.textContent !== text) { el.textContent = text; } }
  function setStatus(el, status) {
    if (!el) { return; }
    setText(el, status.replace(/_/g, " "));
    el.className = el.className.replace(/\bstatus-\S+/g, "") + " status-" + status;
  }

  function apply(state) {
    var request = state.request;
    setStatus(document.getElementById("request-status"), request.status);
    setText(document.getElementById("request-opendsr"), request.opendsr_status.replace(/_/g, " "));
    var deadline = document.getElementById("request-deadline");
    if (deadline) {
      setText(deadline, state.deadline.text);
      deadline.className = "deadline deadline-" + state.deadline["class"];
    }
    var expected = document.getElementById("request-expected");
    if (expected && request.expected_completion_at) {
      setText(expected, request.expected_completion_at.slice(0, 16).replace("T", " ") + " UTC");
    }
    state.jobs.forEach(function (job) {
      var row = jobs.querySelector('tr[data-job-id="' + job.id + '"]');
      if (!row) { return; }
      setStatus(row.querySelector('[data-field="status"]'), job.status);
      setText(row.querySelector('[data-field="phase"]'), job.phase);
      var bar = row.querySelector('[data-field="progress"]');
      if (bar) { bar.value = job.progress_percent; bar.textContent = job.progress_percent + "%"; }
      setText(row.querySelector('[data-field="percent"]'), (Math.round(job.progress_percent * 10) / 10) + "%");
      setText(row.querySelector('[data-field="eta"]'), job.eta);
    });
    jobs.dataset.status = request.status;
    return ["pending", "running"].indexOf(request.status) < 0;
  }

  function refreshOutcome() {
    fetch(window.location.pathname, { credentials: "same-origin", cache: "no-store" })
      .then(function (r) { return r.ok ? r.text() : null; })
      .then(function (html) {
        if (!html) { return; }
        var fresh = new DOMParser().parseFromString(html, "text/html").getElementById("outcome");
        var current = document.getElementById("outcome");
        if (fresh && current) { current.replaceWith(fresh); }
        setText(note, "Finished.");
      });
  }

  function poll() {
    var headers = { "Accept": "application/json" };
    if (etag) { headers["If-None-Match"] = etag; }
    fetch(url, { credentials: "same-origin", cache: "no-store", headers: headers })
      .then(function (r) {
        if (r.status === 304) { return null; }
        if (r.status === 401) { window.location.assign("/dashboard/sign-in?next=" + encodeURIComponent(window.location.pathname)); return null; }
        if (!r.ok) { throw new Error("HTTP " + r.status); }
        etag = r.headers.get("ETag");
        return r.json();
      })
      .then(function (state) {
        if (state && apply(state)) { finished = true; refreshOutcome(); return; }
        window.setTimeout(poll, every);
      })
      .catch(function () {
        setText(note, "Could not reach the service; retrying.");
        window.setTimeout(poll, every * 3);
      });
  }

  if (!finished) { window.setTimeout(poll, every); }
})();
