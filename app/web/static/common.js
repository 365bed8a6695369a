/* Shared by the dashboard and the portal: the API (signed in by the session cookie, the
   CSRF header on what is posted), times in the feeder's zone, charts, the event stream. */
"use strict";

const Market = (() => {
  const body = document.body;
  const tz = body.dataset.timezone || "UTC";
  const csrf = (document.querySelector('meta[name="csrf-token"]') || {}).content || "";

  class ApiError extends Error {
    constructor(status, problem) {
      super((problem && (problem.detail || problem.title)) || `HTTP ${status}`);
      this.status = status;
      this.problem = problem || {};
    }
  }

  async function api(path, options = {}) {
    const method = (options.method || "GET").toUpperCase();
    const headers = { Accept: "application/json", ...(options.headers || {}) };
    if (method !== "GET") headers["X-CSRF-Token"] = csrf;
    let payload;
    if (options.json !== undefined) {
      headers["Content-Type"] = "application/json";
      payload = JSON.stringify(options.json);
    }
    const r = await fetch(path, { method, headers, body: payload, credentials: "same-origin" });
    if (r.status === 401) {  // the session ended (signed out elsewhere, or expired)
      window.location.assign("/login?next=" + encodeURIComponent(window.location.pathname));
      throw new ApiError(401, null);
    }
    const text = await r.text();
    const data = text ? JSON.parse(text) : null;
    if (!r.ok) throw new ApiError(r.status, data);
    return data;
  }

  const timeFmt = new Intl.DateTimeFormat("en-US", { timeZone: tz, hour: "2-digit", minute: "2-digit", hourCycle: "h23" });
  const dayFmt = new Intl.DateTimeFormat("en-CA", { timeZone: tz, year: "numeric", month: "2-digit", day: "2-digit" });
  const clockFmt = new Intl.DateTimeFormat("en-US", { timeZone: tz, month: "short", day: "numeric", hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23" });
  const t = (iso) => new Date(iso);
  const hhmm = (iso) => iso ? timeFmt.format(t(iso)) : "—";
  const span = (iso) => iso ? `${hhmm(iso)}–${timeFmt.format(new Date(t(iso).getTime() + 300000))}` : "—";
  const localDay = (iso) => dayFmt.format(t(iso));  // YYYY-MM-DD in the feeder's zone
  const num = (x, digits = 2) => (x === null || x === undefined || Number.isNaN(x)) ? "—" : Number(x).toFixed(digits);
  const sci = (x) => (x === null || x === undefined) ? "—" : Number(x).toExponential(1);
  const usd = (s) => (s === null || s === undefined) ? "—" : "$" + Number(s).toFixed(2);

  function el(tag, attrs = {}, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "class") e.className = v;
      else if (k === "text") e.textContent = v;
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children) if (c !== null && c !== undefined) e.append(c);
    return e;
  }

  function badge(kind, text) { return el("span", { class: "badge " + kind, text: text || kind }); }

  /* rows: arrays of cells (text or nodes), or {cells, class, key, data} (data: the row's
     data-* attributes, as dataset names: {lastSocMwh: 0.2} is data-last-soc-mwh). */
  function fillTable(table, rows) {
    const tbody = table.tBodies[0];
    tbody.replaceChildren(...rows.map((row) => {
      const spec = Array.isArray(row) ? { cells: row } : row;
      const tr = el("tr", { class: spec.class, "data-key": spec.key },
        ...spec.cells.map((c) => el("td", typeof c === "number" ? { class: "num" } : {}, c instanceof Node ? c : String(c))));
      for (const [k, v] of Object.entries(spec.data || {})) if (v !== null && v !== undefined) tr.dataset[k] = String(v);
      return tr;
    }));
  }

  const KINDS = { flexible_load: "flexible load", generator: "generator", storage: "battery" };
  const kindLabel = (kind) => KINDS[kind] || kind;

  function announce(text) { document.getElementById("live").textContent = text; }

  async function showClock() {
    try {
      const c = await api("/v1/clock");
      const node = document.getElementById("market-clock");
      if (node) node.textContent = `${clockFmt.format(t(c.now))} (${c.kind})`;
      return c;
    } catch (e) { return null; }
  }

  /* A uPlot chart that fills its container's width and follows it. */
  const charts = new Map();
  function chart(id, series, data, extra = {}) {
    const node = document.getElementById(id);
    const width = Math.max(node.clientWidth, 280);
    const height = window.innerWidth < 600 ? 200 : 240;
    const old = charts.get(id);
    const same = old && old.series.length === series.length + 1 &&
      series.every((x, k) => x.label === old.series[k + 1].label);
    if (same) {
      old.setData(data);
      return old;
    }
    if (old) old.destroy();
    const opts = {
      width, height, series: [{}, ...series],
      tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), tz),
      scales: { x: { time: true }, ...(extra.scales || {}) },
      axes: extra.axes || [{ space: 80 }, { size: 55 }],
      legend: { live: true },
      cursor: { drag: { x: true, y: false } },
    };
    const u = new uPlot(opts, data, node);
    charts.set(id, u);
    return u;
  }
  new ResizeObserver(() => {
    for (const [id, u] of charts) {
      const w = Math.max(document.getElementById(id).clientWidth, 280);
      if (Math.abs(w - u.width) > 4) u.setSize({ width: w, height: u.height });
    }
  }).observe(document.body);

  const palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
    "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#ad494a", "#637939", "#843c39", "#5254a3"];

  /* The market's server-sent events; EventSource reconnects by itself with Last-Event-ID. */
  function stream(handlers) {
    const es = new EventSource("/v1/stream");
    for (const [name, fn] of Object.entries(handlers)) {
      es.addEventListener(name, (ev) => fn(JSON.parse(ev.data)));
    }
    es.addEventListener("error", () => {
      if (es.readyState === EventSource.CLOSED) {  // refused (signed out): check the session
        api("/v1/clock").then(() => api("/v1/market")).catch(() => {});
      }
    });
    return es;
  }

  function debounce(fn, ms) {
    let timer = null;
    return () => { clearTimeout(timer); timer = setTimeout(fn, ms); };
  }

  return { api, ApiError, tz, hhmm, span, localDay, num, sci, usd, el, badge, fillTable, kindLabel,
    announce, showClock, chart, palette, stream, debounce };
})();
