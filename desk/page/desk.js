// The operator's page of the INSIGHT help desk (docs/desk.md, "The operator's page").
//
// Plain script, no build step, no framework: it polls the desk's JSON API for the open requests
// (every POLL_MS) and the recently answered ones, keeps one card per open request (updated in
// place, so a note being typed and the selection survive each poll), and posts the operator's
// answer with the session's CSRF token. Every string a robot sent reaches the DOM through
// textContent or an attribute, never as HTML: the desk's CSP forbids inline script anyway.
"use strict";

(() => {
  const POLL_MS = 500;               // open requests: a new one shows within a second
  const ANSWERED_EVERY_MS = 2000;    // the recently answered table
  const FETCH_TIMEOUT_MS = 5000;
  const ANSWERED_LIMIT = 20;
  const ABORT_CONFIRM_MS = 4000;     // abort needs a second press within this window
  const LABELS = { take_over: "take over", resume: "resume (false alarm)", abort: "abort" };
  const SVG_NS = "http://www.w3.org/2000/svg";

  const csrf = document.querySelector('meta[name="csrf-token"]').getAttribute("content");
  const el = (id) => document.getElementById(id);
  const openList = el("open");
  const cards = new Map();           // request_id -> {li, request, busy}
  let selectedId = null;
  let lastAnsweredFetch = 0;
  let abortArmed = null;             // {id, until}
  let openTag = null;                // the ETag of the open list on the page: sent as If-None-Match
  let openFetchedAt = 0;             // when that list was fetched (its ages count on from there)

  // ---- talking to the desk ------------------------------------------------------------------

  async function api(path, options = {}) {
    const ctrl = new AbortController();
    const timer = setTimeout(() => ctrl.abort(), FETCH_TIMEOUT_MS);
    try {
      const resp = await fetch(path, { credentials: "same-origin", signal: ctrl.signal, ...options });
      if (resp.status === 401) {     // the session ended (logout elsewhere, desk restarted with a new key)
        window.location.assign("/login");
        throw new Error("not logged in");
      }
      let body = null;
      if (resp.status !== 304) {
        try { body = await resp.json(); } catch (_) { body = null; }
      }
      return { status: resp.status, body, etag: resp.headers.get("ETag") };
    } finally {
      clearTimeout(timer);
    }
  }

  function errorText(body) {
    const e = body && body.error;
    if (!e) return "unexpected reply";
    return `${e.field}: expected ${e.expected}, got ${e.got}`;
  }

  // ---- formatting ---------------------------------------------------------------------------

  function formatAge(seconds) {
    const s = Math.max(0, Math.floor(seconds));
    if (s < 60) return `${s} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${s % 60} s`;
    return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
  }

  function formatTime(unixSeconds) {
    return new Date(unixSeconds * 1000).toLocaleTimeString([], { hour12: false });
  }

  function formatProbability(p) {
    return p === null || p === undefined ? "none (fail-safe)" : Number(p).toFixed(2);
  }

  function decisionsOf(request) {
    let d = request.decisions;
    if (typeof d === "string") {
      try { d = JSON.parse(d); } catch (_) { d = []; }
    }
    return Array.isArray(d) ? d : [];
  }

  // ---- the probability plot (inline SVG, built node by node) --------------------------------

  function svg(name, attrs) {
    const node = document.createElementNS(SVG_NS, name);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
    return node;
  }

  function plot(request) {
    const W = 260, H = 64, PAD = 3;
    const decisions = decisionsOf(request).filter((d) => Array.isArray(d) && d.length >= 3)
      .sort((a, b) => Number(a[0]) - Number(b[0]));
    const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img", class: "plot-svg" });
    const scored = decisions.filter((d) => d[1] !== null && d[1] !== undefined);
    const helps = decisions.filter((d) => d[2]).length;
    const title = svg("title", {});
    title.textContent = decisions.length
      ? `help probability over ${decisions.length} steps: ${helps} asked for help, `
        + `latest ${formatProbability(decisions[decisions.length - 1][1])}`
      : "no decisions sent";
    root.appendChild(title);
    root.appendChild(svg("rect", { x: 0, y: 0, width: W, height: H, class: "plot-bg" }));
    const steps = decisions.map((d) => Number(d[0]));
    const lo = Math.min(...steps, Number(request.step));
    const hi = Math.max(...steps, Number(request.step), lo + 1);
    const x = (step) => PAD + ((step - lo) / (hi - lo)) * (W - 2 * PAD);
    const y = (p) => H - PAD - Number(p) * (H - 2 * PAD);
    root.appendChild(svg("line", { x1: 0, x2: W, y1: y(0.5), y2: y(0.5), class: "plot-mid" }));
    if (scored.length) {
      const points = scored.map((d) => `${x(d[0]).toFixed(1)},${y(d[1]).toFixed(1)}`).join(" ");
      root.appendChild(svg("polyline", { points, class: "plot-line" }));
    }
    // Steps that asked for help: a red bar along the top, one rect per run of consecutive steps
    // (a long episode stays a few nodes); fail-safe decisions (no probability) a tick at the bottom.
    const cell = Math.max(1.5, Math.min(6, (W - 2 * PAD) / (hi - lo)));  // one step's width, px
    const joins = Math.max(1, (hi - lo) / W);                              // steps closer than a pixel
    let run = null;                                                        // [first step, last step]
    const flush = () => {
      if (run) {
        root.appendChild(svg("rect", { x: x(run[0]) - cell / 2, y: 0, width: x(run[1]) - x(run[0]) + cell,
          height: 4, class: "plot-help-run" }));
      }
      run = null;
    };
    for (const d of decisions) {
      const at = Number(d[0]);
      if (!d[2]) flush();
      else if (run && at - run[1] <= joins) run[1] = at;
      else { flush(); run = [at, at]; }
      if (d[1] === null || d[1] === undefined) {
        root.appendChild(svg("rect", { x: x(at) - 1, y: H - PAD - 6, width: 2, height: 6, class: "plot-failsafe" }));
      } else if (d[2] && decisions.length <= 120) {
        root.appendChild(svg("circle", { cx: x(at), cy: y(d[1]), r: 2.2, class: "plot-help" }));
      }
    }
    flush();
    root.appendChild(svg("line", { x1: x(request.step), x2: x(request.step), y1: 0, y2: H, class: "plot-now" }));
    root.setAttribute("aria-label", title.textContent);
    return root;
  }

  // ---- cards for open requests --------------------------------------------------------------

  function text(li, selector, value) {
    li.querySelector(selector).textContent = value;
  }

  function newCard(request) {
    const li = document.getElementById("request-card").content.firstElementChild.cloneNode(true);
    li.dataset.requestId = request.request_id;
    text(li, ".robot", request.robot_id);
    text(li, ".task", request.task || "(no task given)");
    text(li, ".episode", request.episode_id);
    text(li, ".step", String(request.step));
    text(li, ".probability", formatProbability(request.probability));
    text(li, ".reason", request.reason);
    text(li, ".model", request.model_version || "—");
    li.querySelector(".plot").appendChild(plot(request));
    li.setAttribute("aria-label", `robot ${request.robot_id}, episode ${request.episode_id}, step ${request.step}`);
    li.querySelector(".note").setAttribute("aria-label", `Note for robot ${request.robot_id}`);
    if (request.has_frame) {
      const img = li.querySelector(".frame img");
      img.alt = `camera frame of robot ${request.robot_id} at step ${request.step}`;
      img.src = `/api/v1/requests/${encodeURIComponent(request.request_id)}/frame.jpg`;
      img.hidden = false;
      li.querySelector(".noframe").hidden = true;
    }
    for (const button of li.querySelectorAll("button[data-answer]")) {
      button.addEventListener("click", () => answer(request.request_id, button.dataset.answer));
    }
    li.addEventListener("click", (ev) => {
      if (!ev.target.closest("button, textarea")) select(request.request_id, true);
    });
    li.addEventListener("focusin", () => { if (selectedId !== request.request_id) select(request.request_id, false); });
    return { li, request, busy: false };
  }

  function updateAge(card, fetchedAt) {
    const age = Number(card.request.age_s) + (Date.now() - fetchedAt) / 1000;
    text(card.li, ".age", `waiting ${formatAge(age)}`);
    card.li.classList.toggle("stale", age > 60);
  }

  function renderOpen(requests, fetchedAt, total) {
    const seen = new Set();
    requests.forEach((request, i) => {
      seen.add(request.request_id);
      let card = cards.get(request.request_id);
      if (!card) {
        card = newCard(request);
        cards.set(request.request_id, card);
      }
      card.request = { ...card.request, age_s: request.age_s };
      updateAge(card, fetchedAt);
      if (openList.children[i] !== card.li) openList.insertBefore(card.li, openList.children[i] || null);
    });
    for (const id of [...cards.keys()]) {
      const card = cards.get(id);
      if (seen.has(id) || card.busy) continue;
      if (id === selectedId || card.li.querySelector(".note").value) {
        say(`Robot ${card.request.robot_id}'s request was answered by another operator.`, "warn");
      }
      removeCard(id);
    }
    const count = cards.size;
    // The desk sends at most one page of open requests; `open_total` counts them all ("200 of 950").
    const all = Number.isInteger(total) && total > count ? total : count;
    el("open-count").textContent = all > count ? `${count} of ${all}` : String(count);
    el("open-count").title = all > count ? `showing the oldest ${count} of ${all} open requests` : "";
    el("empty").hidden = count > 0;
    document.title = all ? `(${all}) INSIGHT help desk` : "INSIGHT help desk";
    if ((selectedId === null || !cards.has(selectedId)) && count) {
      select(openList.firstElementChild.dataset.requestId, false);
    }
  }

  function removeCard(id) {
    const card = cards.get(id);
    if (!card) return;
    const ids = [...openList.children].map((li) => li.dataset.requestId);
    const index = ids.indexOf(id);
    const hadFocus = card.li.contains(document.activeElement);
    card.li.remove();
    cards.delete(id);
    if (selectedId === id) {
      selectedId = null;
      const next = openList.children[Math.min(index, openList.children.length - 1)];
      if (next) select(next.dataset.requestId, hadFocus);
    }
  }

  function select(id, focus) {
    selectedId = id;
    for (const [cid, card] of cards) {
      const on = cid === id;
      card.li.classList.toggle("selected", on);
      if (on) card.li.setAttribute("aria-current", "true");
      else card.li.removeAttribute("aria-current");
    }
    const card = cards.get(id);
    if (card) {
      card.li.scrollIntoView({ block: "nearest" });
      if (focus) card.li.focus({ preventScroll: true });
    }
  }

  function moveSelection(delta) {
    const ids = [...openList.children].map((li) => li.dataset.requestId);
    if (!ids.length) return;
    const at = ids.indexOf(selectedId);
    const next = at < 0 ? 0 : Math.max(0, Math.min(ids.length - 1, at + delta));
    select(ids[next], true);
  }

  // ---- answering ----------------------------------------------------------------------------

  function say(message, kind) {
    const m = el("message");
    m.textContent = message;
    m.dataset.kind = kind;
  }

  function armAbort(id) {
    disarmAbort();
    const card = cards.get(id);
    abortArmed = { id, until: Date.now() + ABORT_CONFIRM_MS };
    card.li.querySelector("button.abort").classList.add("armed");
    say(`Press a (or the abort button) again to abort robot ${card.request.robot_id}'s episode.`, "warn");
    setTimeout(() => {
      if (abortArmed && abortArmed.id === id && Date.now() >= abortArmed.until) {
        disarmAbort();
        say(`Abort of robot ${card.request.robot_id}'s episode not confirmed.`, "");
      }
    }, ABORT_CONFIRM_MS + 50);
  }

  function disarmAbort() {
    if (abortArmed && cards.has(abortArmed.id)) {
      cards.get(abortArmed.id).li.querySelector("button.abort").classList.remove("armed");
    }
    abortArmed = null;
  }

  async function answer(id, kind) {
    const card = cards.get(id);
    if (!card || card.busy) return;
    if (kind === "abort" && !(abortArmed && abortArmed.id === id && Date.now() < abortArmed.until)) {
      armAbort(id);
      return;
    }
    disarmAbort();
    const robot = card.request.robot_id;
    const note = card.li.querySelector(".note").value;
    card.busy = true;
    card.li.classList.add("busy");
    card.li.querySelectorAll("button").forEach((b) => { b.disabled = true; });
    try {
      const { status, body } = await api(`/api/v1/requests/${encodeURIComponent(id)}/answer`, {
        method: "POST",
        headers: { "Content-Type": "application/json", "X-CSRF-Token": csrf },
        body: JSON.stringify({ answer: kind, note }),
      });
      if (status === 200) {
        say(`Answered robot ${robot}: ${LABELS[kind]}.`, "ok");
        card.busy = false;
        removeCard(id);
        lastAnsweredFetch = 0;       // show it in the answered table on the next poll
      } else if (status === 409) {
        const first = await whoAnswered(id, body);
        say(`Robot ${robot} was already answered: ${first}.`, "warn");
        card.busy = false;
        removeCard(id);
        lastAnsweredFetch = 0;
      } else {
        say(`The desk refused the answer for robot ${robot} (${status}): ${errorText(body)}`, "error");
        release(card);
      }
    } catch (err) {
      say(`Could not reach the desk to answer robot ${robot}: ${err.message}. The request is still open.`, "error");
      release(card);
    }
  }

  function release(card) {
    card.busy = false;
    card.li.classList.remove("busy");
    card.li.querySelectorAll("button").forEach((b) => { b.disabled = false; });
  }

  async function whoAnswered(id, body) {
    let r = body && (body.answered_by ? body : body.error && body.error.answered_by ? body.error : null);
    if (!r) {
      const got = await api(`/api/v1/requests/${encodeURIComponent(id)}`);
      r = got.status === 200 ? got.body : null;
    }
    if (!r || !r.answered_by) return "by another operator";
    const when = r.answered_at ? ` at ${formatTime(r.answered_at)}` : "";
    return `${LABELS[r.answer] || r.answer} by ${r.answered_by}${when}`;
  }

  // ---- the recently answered table ----------------------------------------------------------

  function cell(row, value, cls) {
    const td = document.createElement("td");
    td.textContent = value;
    if (cls) td.className = cls;
    row.appendChild(td);
  }

  function renderAnswered(requests) {
    const rows = requests.map((r) => {
      const tr = document.createElement("tr");
      tr.dataset.requestId = r.request_id;
      cell(tr, r.answered_at ? formatTime(r.answered_at) : "");
      cell(tr, LABELS[r.answer] || String(r.answer), `answer ${r.answer}`);
      cell(tr, r.answered_by || "");
      cell(tr, r.robot_id);
      cell(tr, `${r.episode_id} · ${r.step}`);
      cell(tr, r.task);
      cell(tr, r.answered_at ? formatAge(r.answered_at - r.raised_at) : "");
      cell(tr, r.note || "");
      return tr;
    });
    el("answered").replaceChildren(...rows);
  }

  // ---- the poll loop ------------------------------------------------------------------------

  function live(state, message) {
    const p = el("live");
    p.dataset.state = state;
    p.textContent = message;
  }

  async function poll() {
    try {
      // 304: the open list is what the page shows (same requests, same states): keep the cards,
      // count their ages on; the desk sent no body.
      const conditional = openTag ? { headers: { "If-None-Match": openTag } } : {};
      const { status, body, etag } = await api("/api/v1/requests?state=open", conditional);
      if (status === 304) {
        for (const card of cards.values()) updateAge(card, openFetchedAt);
      } else {
        if (status !== 200 || !body || !Array.isArray(body.requests)) throw new Error(errorText(body));
        openFetchedAt = Date.now();
        renderOpen(body.requests, openFetchedAt, body.open_total);
        openTag = etag;
      }
      if (Date.now() - lastAnsweredFetch >= ANSWERED_EVERY_MS) {
        lastAnsweredFetch = Date.now();
        const answered = await api(`/api/v1/requests?state=answered&limit=${ANSWERED_LIMIT}`);
        if (answered.status === 200 && answered.body) renderAnswered(answered.body.requests || []);
      }
      live("ok", `live · ${formatTime(Date.now() / 1000)}`);
    } catch (err) {
      live("down", `desk unreachable, retrying (${err.message})`);
    } finally {
      setTimeout(poll, POLL_MS);
    }
  }

  // ---- keyboard -----------------------------------------------------------------------------

  function onKey(ev) {
    if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const target = ev.target;
    const typing = target instanceof HTMLElement && target.closest("textarea, input, select");
    if (typing) {
      if (ev.key === "Escape") {
        target.blur();
        if (selectedId) select(selectedId, true);
      }
      return;
    }
    const keys = {
      j: () => moveSelection(1), ArrowDown: () => moveSelection(1),
      k: () => moveSelection(-1), ArrowUp: () => moveSelection(-1),
      t: () => selectedId && answer(selectedId, "take_over"),
      r: () => selectedId && answer(selectedId, "resume"),
      a: () => selectedId && answer(selectedId, "abort"),
      n: () => selectedId && cards.get(selectedId).li.querySelector(".note").focus(),
    };
    const action = keys[ev.key];
    if (!action) return;
    ev.preventDefault();             // n must not type an "n" into the note it focuses
    action();
  }

  document.addEventListener("keydown", onKey);
  poll();
})();
