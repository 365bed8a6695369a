/* The operator's dashboard: the one-line diagram, the day's charts, the runs and their
   convergence, the participants and the generators' and batteries' dispatch; refreshed whenever the event stream announces a run. A
   banner says when the market is degraded (a run of fallbacks), with the reason. */
"use strict";

(() => {
  const M = Market;
  const SVG = "http://www.w3.org/2000/svg";
  const state = { feeder: null, overview: null, runs: [], selectedRun: null, participants: [] };

  function svg(tag, attrs = {}, text) {
    const e = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  /* LMP colour: blue (cheapest) through yellow to red (dearest) of the interval's LMPs. */
  const RAMP = [[49, 54, 149], [69, 117, 180], [171, 217, 233], [254, 224, 144], [244, 109, 67], [165, 0, 38]];
  function ramp(f) {
    const x = Math.min(Math.max(f, 0), 1) * (RAMP.length - 1);
    const i = Math.min(Math.floor(x), RAMP.length - 2), w = x - i;
    const c = RAMP[i].map((a, k) => Math.round(a + (RAMP[i + 1][k] - a) * w));
    return `rgb(${c[0]},${c[1]},${c[2]})`;
  }

  function hull(points) {  // convex hull, monotone chain
    const p = [...points].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
    if (p.length < 3) return p;
    const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    const lower = [], upper = [];
    for (const q of p) { while (lower.length >= 2 && cross(lower.at(-2), lower.at(-1), q) <= 0) lower.pop(); lower.push(q); }
    for (const q of p.reverse()) { while (upper.length >= 2 && cross(upper.at(-2), upper.at(-1), q) <= 0) upper.pop(); upper.push(q); }
    return lower.slice(0, -1).concat(upper.slice(0, -1));
  }

  const COL = 92, ROW = 78, PAD = 48;
  function pos(b) { return [PAD + b.x * COL, PAD + b.y * ROW]; }

  function drawDiagram() {
    const f = state.feeder, root = document.getElementById("oneline");
    const w = PAD * 2 + COL * Math.max(...f.buses.map((b) => b.x)) + 90;  // + the names
    const h = PAD * 2 + ROW * Math.max(...f.buses.map((b) => b.y)) + 16;
    root.setAttribute("viewBox", `0 0 ${w} ${h}`);
    root.replaceChildren();
    const at = new Map(f.buses.map((b) => [b.bus, b]));
    const areaTint = ["#dfe9f5", "#e6f2e1", "#f6e8dc", "#efe3f3", "#f3f1d9", "#dcf0f0"];
    const areas = svg("g", { class: "areas" });
    f.areas.forEach((a, k) => {
      const pts = f.buses.filter((b) => b.area === a).map(pos);
      const hp = hull(pts);
      const d = hp.length === 1 ? `M${hp[0][0]} ${hp[0][1]}h0.1` : "M" + hp.map((q) => q.join(" ")).join("L") + "Z";
      areas.append(svg("path", { d, fill: areaTint[k % areaTint.length], stroke: areaTint[k % areaTint.length],
        "stroke-width": 54, "stroke-linejoin": "round", "stroke-linecap": "round", opacity: 0.9, "data-area": a }));
      const top = pts.reduce((m, q) => (q[1] < m[1] || (q[1] === m[1] && q[0] < m[0]) ? q : m));
      areas.append(svg("text", { class: "area-label", x: top[0] - 40, y: top[1] - 30 }, `Area ${a}`));
    });
    root.append(areas);
    const lines = svg("g", { class: "branches" });
    for (const br of f.branches) {
      const [x1, y1] = pos(at.get(br.from_bus)), [x2, y2] = pos(at.get(br.to_bus));
      lines.append(svg("line", { x1, y1, x2, y2, class: "branch" + (br.tie_line ? " tie" : ""),
        "data-from": br.from_bus, "data-to": br.to_bus }));
      if (br.tie_line) {
        lines.append(svg("text", { class: "tie-label", x: (x1 + x2) / 2 + 8, y: (y1 + y2) / 2 }, "tie line"));
      }
    }
    root.append(lines);
    const who = new Map();
    for (const p of f.participants) who.set(p.bus, [...(who.get(p.bus) || []), p.name]);
    const nodes = svg("g", { class: "buses" });
    for (const b of f.buses) {
      const [x, y] = pos(b);
      const g = svg("g", { class: "bus" + (b.substation ? " substation" : ""), tabindex: 0,
        "data-bus": b.bus, role: "img", transform: `translate(${x} ${y})` });
      g.append(svg("title", {}, `Bus ${b.bus}`));
      if (b.substation) g.append(svg("rect", { x: -16, y: -16, width: 32, height: 32, rx: 3 }));
      g.append(svg("circle", { r: 12, fill: "#ccc" }));
      g.append(svg("text", { x: 0, y: 4, "text-anchor": "middle" }, String(b.bus)));
      const names = who.get(b.bus) || [];
      names.forEach((n, k) => g.append(svg("text", { class: "participant", x: 16, y: 18 + 11 * k }, "▲ " + n)));
      g.addEventListener("mouseenter", () => tip(b, g));
      g.addEventListener("focus", () => tip(b, g));
      g.addEventListener("mouseleave", hideTip);
      g.addEventListener("blur", hideTip);
      nodes.append(g);
    }
    root.append(nodes);
  }

  function current() {  // the index of the newest binding interval published
    const o = state.overview;
    if (!o) return -1;
    for (let k = o.binding.length - 1; k >= 0; k--) if (o.binding[k] === true) return k;
    return -1;
  }

  function busText(b) {
    const o = state.overview, k = current();
    const lmp = k >= 0 ? o.lmp_usd_per_mwh[String(b.bus)][k] : null;
    const vm = k >= 0 ? o.vm_pu[String(b.bus)][k] : null;
    const names = state.feeder.participants.filter((p) => p.bus === b.bus).map((p) => p.name);
    return `Bus ${b.bus} (area ${b.area}${b.substation ? ", substation" : ""}): LMP ${M.num(lmp)} $/MWh, |V| ${M.num(vm, 4)} pu` +
      (b.load_mw ? `, load ${M.num(b.load_mw, 3)} MW` : "") + (b.pv_mw ? `, PV ${M.num(b.pv_mw, 3)} MW` : "") +
      (names.length ? `; participants: ${names.join(", ")}` : "");
  }

  function tip(b, g) {
    const t = document.getElementById("bus-tip"), wrap = t.parentElement;
    t.textContent = busText(b);
    t.hidden = false;
    const r = g.querySelector("circle").getBoundingClientRect(), w = wrap.getBoundingClientRect();
    const left = Math.min(r.left - w.left + wrap.scrollLeft + 18, wrap.scrollLeft + w.width - t.offsetWidth - 4);
    const above = r.top - w.top - t.offsetHeight - 6;  // above the bus, or below it if no room
    t.style.left = Math.max(left, wrap.scrollLeft) + "px";
    t.style.top = (above >= 0 ? above : r.bottom - w.top + 6) + "px";
  }
  function hideTip() { document.getElementById("bus-tip").hidden = true; }

  function colourDiagram() {
    const o = state.overview, k = current();
    const label = document.getElementById("diagram-interval");
    const legend = document.getElementById("lmp-legend");
    if (k < 0) { label.textContent = "· no binding interval yet today"; legend.replaceChildren(); return; }
    const vals = o.buses.map((b) => o.lmp_usd_per_mwh[String(b)][k]).filter((v) => v !== null);
    const lo = Math.min(...vals), hi = Math.max(...vals);
    for (const g of document.querySelectorAll("#oneline .bus")) {
      const b = state.feeder.buses.find((x) => x.bus === Number(g.dataset.bus));
      const v = o.lmp_usd_per_mwh[String(b.bus)][k];
      g.querySelector("circle").setAttribute("fill", v === null ? "#ccc" : ramp(hi > lo ? (v - lo) / (hi - lo) : 0.5));
      g.dataset.lmp = v === null ? "" : String(v);
      g.dataset.vm = String(o.vm_pu[String(b.bus)][k]);
      g.setAttribute("aria-label", busText(b));
      g.querySelector("title").textContent = busText(b);
    }
    label.textContent = `· binding interval ${M.span(o.intervals[k])} (run ${o.run_id[k]})`;
    label.dataset.interval = o.intervals[k];
    const bar = M.el("span", { class: "ramp" });
    bar.style.background = `linear-gradient(to right, ${[0, 0.2, 0.4, 0.6, 0.8, 1].map(ramp).join(",")})`;
    legend.replaceChildren(M.el("span", { text: `${M.num(lo)} $/MWh` }), bar, M.el("span", { text: `${M.num(hi)} $/MWh` }));
  }

  function drawCharts() {
    const o = state.overview;
    document.getElementById("day-label").textContent = `· ${o.day} (${o.timezone})`;
    const x = o.intervals.map((s) => Date.parse(s) / 1000);
    const busSeries = o.buses.map((b, k) => ({ label: `bus ${b}`, stroke: M.palette[k % M.palette.length], width: 1.2 }));
    M.chart("chart-lmp", [...busSeries, { label: "wholesale", stroke: "#000", width: 2, dash: [6, 4] }],
      [x, ...o.buses.map((b) => o.lmp_usd_per_mwh[String(b)]), o.wholesale_usd_per_mwh]);
    M.chart("chart-power", [
      { label: "demand", stroke: "#1f77b4", width: 2 },
      { label: "PV", stroke: "#e0a000", width: 2, fill: "rgba(224,160,0,0.12)" },
      { label: "net load", stroke: "#2ca02c", width: 2 },
      { label: "import", stroke: "#d62728", width: 2, dash: [5, 3] },
    ], [x, o.demand_mw, o.pv_mw, o.net_load_mw, o.import_mw]);
    M.chart("chart-vg", [
      { label: "VG cleared", stroke: "#9467bd", width: 2, fill: "rgba(148,103,189,0.15)" },
      { label: "VG offered", stroke: "#8c564b", width: 1.5, dash: [4, 3] },
      { label: "losses", stroke: "#7f7f7f", width: 2 },
      { label: "bus storage", stroke: "#17becf", width: 1.5 },
    ], [x, o.virtual_generation_mw, o.offered_mw, o.losses_mw, o.storage_mw]);
  }

  function gap(r) {
    const c = r.centralized_check;
    return c && c.relative_deviation !== undefined ? c.relative_deviation : null;
  }

  function runBadges(r) {
    const out = [M.badge(r.status)];
    if (r.fallback) out.push(M.badge("fallback"));
    if (r.late) out.push(M.badge("late"));
    return out;
  }

  function showLastRun() {
    const box = document.getElementById("last-run");
    const r = state.runs.find((x) => !["queued", "running"].includes(x.status)) || state.runs[0];
    if (!r) { box.textContent = "No run yet."; return; }
    box.dataset.runId = r.id;
    const rows = [
      ["Run", M.el("span", { id: "last-run-id", text: `#${r.id}` })],
      ["Interval", `${M.span(r.interval_start)} (binding)`],
      ["Status", M.el("span", { id: "last-run-status" }, ...runBadges(r))],
      ["Prices from", M.el("span", { id: "last-run-source", text: r.price_source || "—" })],
      ["Iterations", String(r.iterations ?? "—")],
      ["Consensus violation", M.sci(r.consensus_violation)],
      ["Gap to centralized", gap(r) === null ? "not checked" : M.sci(gap(r))],
      ["Objective", r.objective_usd_per_h === null ? "—" : `${M.num(r.objective_usd_per_h)} $/h`],
      ["Build / solve", `${M.num(r.build_seconds, 2)} s / ${M.num(r.solve_seconds, 2)} s`],
      ["Finished", r.finished_at ? M.hhmm(r.finished_at) : "—"],
    ];
    if (r.failure_reason) rows.push(["Reason", r.failure_reason]);
    box.replaceChildren(...rows.flatMap(([k, v]) => [M.el("span", { class: "k", text: k }), M.el("span", {}, v)]));
  }

  function showRuns() {
    const table = document.getElementById("runs-table");
    M.fillTable(table, state.runs.map((r) => ({
      key: r.id,
      class: [r.status === "failed" && "failed", r.status === "missed" && "missed", r.late && "late", r.fallback && "fallback"].filter(Boolean).join(" "),
      cells: [`#${r.id}`, M.span(r.interval_start), M.el("span", {}, ...runBadges(r)), r.price_source || "—",
        r.iterations ?? "—", M.sci(r.consensus_violation), gap(r) === null ? "—" : M.sci(gap(r)),
        r.solve_seconds === null ? "—" : M.num(r.solve_seconds, 2),
        r.iterations ? M.el("button", { type: "button", class: "convergence-button", "data-run": r.id,
          "aria-label": `Convergence of run ${r.id}`, text: "Convergence", onclick: () => openConvergence(r.id) }) : ""],
    })));
  }

  async function openConvergence(runId, focus = true) {
    state.selectedRun = runId;
    const [r, h] = await Promise.all([M.api(`/v1/runs/${runId}`), M.api(`/v1/runs/${runId}/history`)]);
    const panel = document.getElementById("convergence");
    panel.hidden = false;
    document.getElementById("convergence-run").textContent = `#${runId}`;
    const ref = r.centralized_check && r.centralized_check.objective_usd_per_h;
    const its = h.iterations || [];
    const gaps = its.map((i) => (ref ? Math.max(Math.abs(i.objective - ref) / Math.abs(ref), 1e-16) : null));
    const summary = [
      ["Method", h.method], ["Iterations", String(its.length)],
      ["Final consensus violation", M.sci(r.consensus_violation)],
      ["Centralized objective", ref ? `${M.num(ref, 4)} $/h` : "not checked"],
      ["Final objective gap", gap(r) === null ? "—" : M.sci(gap(r))],
      ["Local solves / QP", `${M.num(its.reduce((s, i) => s + (i.local_seconds || 0), 0), 3)} s / ${M.num(its.reduce((s, i) => s + (i.qp_seconds || 0), 0), 3)} s`],
    ];
    document.getElementById("convergence-summary").replaceChildren(...summary.flatMap(([k, v]) => [M.el("span", { class: "k", text: k }), M.el("span", {}, v)]));
    M.fillTable(document.getElementById("convergence-table"), its.map((i, k) => [
      i.iteration ?? k, M.num(i.objective, 6), gaps[k] === null ? "—" : M.sci(gaps[k]), M.sci(Math.max(i.consensus_violation, 0)),
      M.num(i.local_seconds, 3), M.num(i.qp_seconds, 3)]));
    const x = its.map((i, k) => i.iteration ?? k);
    const node = document.getElementById("chart-convergence");
    node.replaceChildren();
    const width = Math.max(node.clientWidth, 280);
    new uPlot({
      width, height: 220,
      scales: { x: { time: false }, y: { distr: 3 } },
      axes: [{ label: "iteration", incrs: [1, 2, 5, 10, 20, 50, 100], values: (u, v) => v.map((s) => String(s)) }, { size: 60, values: (u, v) => v.map((s) => (s === null ? "" : s.toExponential(0))) }],
      series: [{ label: "iteration" },
        { label: "consensus violation", stroke: "#d62728", width: 2, points: { show: true } },
        { label: "objective gap", stroke: "#1f77b4", width: 2, points: { show: true } }],
    }, [x, its.map((i) => Math.max(i.consensus_violation, 1e-16)), gaps], node);
    if (focus) document.getElementById("convergence-title").focus();
  }

  async function showParticipants() {
    const o = state.overview;
    const [list, st] = await Promise.all([M.api("/v1/participants?limit=1000"), M.api(`/v1/settlements?day=${o.day}`)]);
    state.participants = list.items;
    const by = new Map(st.participants.map((p) => [p.participant_id, p]));
    const k = current();
    let now = new Map();  // each participant's P in the binding interval
    if (k >= 0) {
      const end = new Date(Date.parse(o.intervals[k]) + 300000).toISOString();
      const d = await M.api(`/v1/dispatch?start=${encodeURIComponent(o.intervals[k])}&end=${encodeURIComponent(end)}`);
      now = new Map(((d.items[0] || {}).participants || []).map((v) => [v.participant_id, v.kind === "flexible_load" ? v.virtual_generation_mw : v.p_mw]));
    }
    document.getElementById("participants-day").textContent = `· ${o.day}`;
    const table = document.getElementById("participants-table");
    M.fillTable(table, list.items.map((p) => {
      const s = by.get(p.id) || {};
      return { key: p.id, class: p.enabled ? "" : "disabled", cells: [p.name + (p.enabled ? "" : " (disabled)"),
        M.el("span", { class: "kind", "data-kind": p.kind, text: M.kindLabel(p.kind) }), p.bus,
        now.has(p.id) ? M.num(now.get(p.id), 4) : "—", M.num(s.energy_out_mwh ?? s.virtual_generation_mwh ?? 0, 4), M.num(s.energy_in_mwh ?? 0, 4),
        M.usd(s.payment_usd ?? 0), M.usd(s.cost_usd ?? 0), M.usd(s.surplus_usd ?? 0)], data: { kind: p.kind } };
    }));
    table.tFoot.replaceChildren(M.el("tr", {}, M.el("th", { scope: "row", text: "Day total" }), M.el("td"), M.el("td"), M.el("td"), M.el("td"), M.el("td"),
      M.el("td", { text: M.usd(st.payment_usd) }), M.el("td", { text: M.usd(st.cost_usd) }), M.el("td", { text: M.usd(st.surplus_usd) })));
  }

  /* The day's binding dispatch of the generators and batteries. Kept between refreshes: an
     interval's binding dispatch is final once its interval has begun, so each refresh asks
     only for the last hour known and what follows (one request, the operator's). */
  const deviceDay = { day: null, items: new Map() };  // interval start -> its participants rows
  async function dayDispatch(o) {
    if (deviceDay.day !== o.day) { deviceDay.day = o.day; deviceDay.items = new Map(); }
    const known = [...deviceDay.items.keys()].map(Date.parse);
    const from = known.length ? Math.max(Date.parse(o.start), Math.max(...known) - 3600e3) : Date.parse(o.start);
    const start = new Date(from).toISOString();
    const d = await M.api(`/v1/dispatch?binding=true&start=${encodeURIComponent(start)}&end=${encodeURIComponent(o.end)}&limit=1000`);
    for (const t of [...deviceDay.items.keys()]) if (Date.parse(t) >= from) deviceDay.items.delete(t);
    for (const it of d.items) deviceDay.items.set(it.interval_start, it.participants || []);
    return [...deviceDay.items.entries()].sort((a, b) => Date.parse(a[0]) - Date.parse(b[0]));
  }

  function ratingsText(p) {
    const n = (v) => M.num(v, 3).replace(/\.?0+$/, "");
    if (p.kind === "generator") {
      return `${n(p.p_min_mw ?? 0)} to ${n(p.p_max_mw)} MW` + (p.q_min_mvar || p.q_max_mvar ? `, ${n(p.q_min_mvar ?? 0)} to ${n(p.q_max_mvar ?? 0)} Mvar` : "") +
        (p.ramp_mw_per_h ? `, ramp ${n(p.ramp_mw_per_h)} MW/h` : "") + (p.s_max_mva ? `, ${n(p.s_max_mva)} MVA` : "");
    }
    return `${n(p.energy_mwh)} MWh (SOC ${n(p.soc_min_mwh)} to ${n(p.soc_max_mwh)}), charge ${n(p.charge_mw)} MW, discharge ${n(p.discharge_mw)} MW` +
      (p.s_max_mva ? `, ${n(p.s_max_mva)} MVA` : "");
  }

  async function showDevices() {
    const o = state.overview;
    const devices = (state.participants || []).filter((p) => p.kind !== "flexible_load");
    const batteries = devices.filter((p) => p.kind === "storage"), generators = devices.filter((p) => p.kind === "generator");
    document.getElementById("devices-day").textContent = `· ${o.day}`;
    document.getElementById("devices-none").hidden = devices.length > 0;
    document.getElementById("devices-wrap").hidden = devices.length === 0;
    document.getElementById("devices-soc-figure").hidden = batteries.length === 0;
    document.getElementById("devices-output-figure").hidden = devices.length === 0;
    if (!devices.length) return;
    const day = await dayDispatch(o);
    const ids = new Set(devices.map((p) => p.id));
    const rows = day.map(([t, ps]) => [t, new Map(ps.filter((r) => ids.has(r.participant_id)).map((r) => [r.participant_id, r]))])
      .filter(([, by]) => by.size > 0);
    const latest = rows.length ? rows.at(-1)[0] : null;
    const table = document.getElementById("devices-table");
    M.fillTable(table, devices.map((p) => {
      const mine = rows.filter(([, by]) => by.has(p.id)).map(([t, by]) => ({ t, ...by.get(p.id) }));
      const last = mine.at(-1);
      const nowRow = last && last.t === latest ? last : null;
      return { key: p.id, cells: [p.name + (p.enabled ? "" : " (disabled)"), M.badge(p.kind, M.kindLabel(p.kind)), p.bus, ratingsText(p),
        mine.length, nowRow ? M.num(nowRow.p_mw, 4) : "—", p.kind === "storage" && last ? M.num(last.soc_mwh, 3) : "—"],
      data: { kind: p.kind, points: mine.length, lastInterval: last ? last.t : null, lastPMw: last ? last.p_mw : null,
        lastSocMwh: last && p.kind === "storage" ? last.soc_mwh : null } };
    }));
    // Over the whole day, as the day's other charts (null: no binding dispatch of it).
    const at = new Map(rows);
    const series = (p, field) => o.intervals.map((t) => { const r = (at.get(t) || new Map()).get(p.id); return r ? r[field] : null; });
    const colour = (p) => M.palette[devices.indexOf(p) % M.palette.length];  // one per device
    if (batteries.length) {
      document.getElementById("chart-device-soc").dataset.points = String(rows.filter(([, by]) => batteries.some((p) => by.has(p.id))).length);
      M.chart("chart-device-soc", batteries.map((p) => ({ label: p.name, stroke: colour(p), width: 2 })),
        // at each interval's end, from the day's start (none there) as the day's other charts
        [[Date.parse(o.start) / 1000, ...o.intervals.map((t) => Date.parse(t) / 1000 + 300)], ...batteries.map((p) => [null, ...series(p, "soc_mwh")])],
        { scales: { y: { range: (u, lo, hi) => [0, Math.max(hi ?? 0, ...batteries.map((p) => p.energy_mwh || 0)) * 1.05 || 1] } } });
    }
    document.getElementById("chart-device-output").dataset.points = String(rows.length);
    M.chart("chart-device-output", [...generators, ...batteries].map((p) => (p.kind === "storage"
      ? { label: `${p.name} (net)`, stroke: colour(p), width: 2, dash: [5, 3] } : { label: p.name, stroke: colour(p), width: 2 })),
    [o.intervals.map((t) => Date.parse(t) / 1000), ...[...generators, ...batteries].map((p) => series(p, "p_mw"))]);
  }

  /* The centralized check of an ALADIN run is solved after the run is published: ask for
     it again until it is there (a few seconds), then show the gap. */
  let checking = null;
  function awaitCheck() {
    const r = state.runs.find((x) => x.status === "succeeded");
    if (!r || r.centralized_check || !r.settings.centralized_check || r.price_source === "centralized" || checking === r.id) return;
    checking = r.id;
    let tries = 0;
    const poll = async () => {
      const now = await M.api(`/v1/runs/${r.id}`);
      if (now.centralized_check) {
        Object.assign(r, now);
        showLastRun();
        showRuns();
        if (state.selectedRun === r.id) openConvergence(r.id, false);
      } else if (++tries < 60 && checking === r.id) setTimeout(poll, 1000);
    };
    setTimeout(poll, 500);
  }

  /* The market's health: from GET /v1/market, the stream's `market` events and each `run`
     event's health; the banner shows while degraded, with the reason, and is gone when ok. */
  function showHealth(degraded, reason) {
    const box = document.getElementById("market-degraded");
    const was = !box.hidden;
    document.getElementById("market-degraded-reason").textContent = degraded ? (reason || "") : "";
    box.hidden = !degraded;
    document.body.dataset.health = degraded ? "degraded" : "ok";
    if (was && !degraded) M.announce("The market is healthy again");
  }

  let refreshing = null;
  async function refresh() {
    const c = await M.showClock();
    const day = c ? c.now_local.slice(0, 10) : "";
    const [o, runs, market] = await Promise.all([M.api(`/v1/overview${day ? "?day=" + day : ""}`),
      M.api("/v1/runs?limit=100"), M.api("/v1/market")]);
    showHealth(market.health === "degraded", market.health_reason);
    state.overview = o;
    state.runs = runs.items;
    colourDiagram();
    drawCharts();
    showLastRun();
    showRuns();
    awaitCheck();
    await showParticipants();
    await showDevices();
    document.body.dataset.refreshedAt = new Date().toISOString();
    document.body.dataset.lastRun = state.runs.length ? String(state.runs[0].id) : "";
  }
  function refreshSoon() {  // one refresh at a time; a run during one asks for another
    refreshing = (refreshing || Promise.resolve()).then(refresh).catch((e) => {
      document.getElementById("last-run").textContent = "Could not load: " + e.message;
    });
    return refreshing;
  }

  async function start() {
    state.feeder = await M.api("/v1/feeder");
    drawDiagram();
    await refreshSoon();
    M.stream({
      run: (r) => {
        M.announce(`Run ${r.run_id} for ${M.span(r.interval_start)}: ${r.status}${r.price_source ? ", prices from " + r.price_source : ""}`);
        if (r.health) showHealth(r.health === "degraded", r.health_reason);
        refreshSoon();
      },
      market: (h) => showHealth(h.health === "degraded", h.reason),
    });
    setInterval(M.showClock, 5000);
  }
  start();
})();
