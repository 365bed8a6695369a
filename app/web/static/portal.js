/* A participant's portal: its prices, bids (and a form to post one, in its kind's form),
   what it cleared (a flexible load's virtual generation, a generator's output, a battery's
   charging and state of charge) and settlement; refreshed by the event stream's prices and
   dispatch. */
"use strict";

(() => {
  const M = Market;
  const ds = document.body.dataset;
  const bus = Number(ds.bus);
  const me = Number(ds.participantId);
  const kind = ds.kind || "flexible_load";
  // Its ratings, from the page (data-soc-min-mwh="0.05" ...; absent: none).
  const rating = (name) => {
    const v = ds[name.replace(/_([a-z])/g, (_, c) => c.toUpperCase())];
    return v === undefined || v === "" ? null : Number(v);
  };
  const DT_H = 5 / 60;  // an interval, h
  const MAX_STEPS = 10;
  let today = null;

  function badges(binding, stale) {
    const out = [M.badge(binding ? "binding" : "advisory")];
    if (stale) out.push(M.badge("stale"));
    return M.el("span", {}, ...out);
  }

  async function showPrices() {
    const p = await M.api(`/v1/prices?bus=${bus}`);
    M.fillTable(document.getElementById("prices-table"), p.items.map((r) => ({
      key: r.interval_start, class: r.binding ? "current" : "",
      cells: [M.span(r.interval_start), M.num(r.lmp_usd_per_mwh), badges(r.binding, r.stale)] })));
  }

  function dayWindow(clock) {  // a window that holds the feeder's whole local day
    const now = Date.parse(clock.now);
    const start = new Date(now - 24 * 3600e3).toISOString();
    const end = new Date(now + 3 * 3600e3).toISOString();
    return `start=${encodeURIComponent(start)}&end=${encodeURIComponent(end)}`;
  }

  async function showDayChart(clock) {
    const p = await M.api(`/v1/prices?bus=${bus}&${dayWindow(clock)}&limit=10000`);
    const items = p.items.filter((r) => M.localDay(r.interval_start) === today);
    const x = items.map((r) => Date.parse(r.interval_start) / 1000);
    M.chart("chart-my-lmp", [
      { label: "binding", stroke: "#1e7a3c", width: 2 },
      { label: "advisory", stroke: "#0b5cad", width: 2, dash: [5, 3] },
    ], [x, items.map((r) => (r.binding ? r.lmp_usd_per_mwh : null)), items.map((r) => (r.binding ? null : r.lmp_usd_per_mwh))]);
  }

  async function showBids() {
    const b = await M.api("/v1/bids?limit=50");
    // A step bid shows its steps where a quadratic bid has B, and their MW together as its offer.
    const steps = (r) => r.segments.map((x) => `${M.num(x.mw, 3)} MW at ${M.num(x.usd_per_mwh)}`).join(", ");
    const offered = (r) => (r.segments ? r.segments.reduce((sum, x) => sum + x.mw, 0) : r.p_flex_mw);
    const cells = {
      flexible_load: (r) => [M.num(r.a_usd_per_mw2h), r.segments ? steps(r) : M.num(r.b_usd_per_mwh), M.num(r.c_usd_per_h), M.num(offered(r), 3)],
      generator: (r) => [M.num(r.a_usd_per_mw2h), r.segments ? steps(r) : M.num(r.b_usd_per_mwh), M.num(r.c_usd_per_h),
        r.p_max_mw === null ? "none" : M.num(r.p_max_mw, 3)],
      storage: (r) => [M.num(r.b_usd_per_mwh), r.soc_target_mwh === null ? "none" : M.num(r.soc_target_mwh, 3)],
    }[kind];
    M.fillTable(document.getElementById("bids-table"), b.items.map((r) => ({
      key: r.id, class: "bid",
      cells: [`#${r.id}`, r.standing ? "standing" : M.span(r.interval_start), ...cells(r),
        M.badge(r.status === "active" ? "binding" : "advisory", r.status)] })));
  }

  async function showDispatch() {  // a flexible load's: the current plan's intervals
    const d = await M.api("/v1/dispatch");
    const rows = [];
    for (const it of d.items) {
      for (const v of it.virtual_generation) {
        rows.push({ key: it.interval_start, class: it.binding ? "current" : "",
          cells: [M.span(it.interval_start), M.num(v.p_mw, 4), M.num(v.offered_mw, 4), M.num(v.lmp_usd_per_mwh), badges(it.binding, it.stale)] });
      }
    }
    M.fillTable(document.getElementById("vg-table"), rows);
  }

  /* A generator's or a battery's binding intervals of the day: its own row of each. */
  async function myBinding(clock) {
    const d = await M.api(`/v1/dispatch?binding=true&${dayWindow(clock)}&limit=1000`);
    const out = [];
    for (const it of d.items) {
      if (M.localDay(it.interval_start) !== today) continue;
      const mine = (it.participants || []).find((p) => p.participant_id === me);
      if (mine) out.push({ t: it.interval_start, run: it.run_id, stale: it.stale, ...mine });
    }
    return out.sort((a, b) => Date.parse(a.t) - Date.parse(b.t));
  }

  function kv(box, rows) {
    box.replaceChildren(...rows.flatMap(([k, v]) => [M.el("span", { class: "k", text: k }), M.el("span", {}, v)]));
  }

  function setData(node, data) {  // data-* attributes (null: removed)
    for (const [k, v] of Object.entries(data)) {
      if (v === null || v === undefined) delete node.dataset[k]; else node.dataset[k] = String(v);
    }
  }

  async function showOutput(clock) {  // a generator's
    const rows = await myBinding(clock);
    const last = rows.at(-1) || null;
    const box = document.getElementById("output-now"), chartNode = document.getElementById("chart-output");
    const attrs = { points: rows.length, lastInterval: last && last.t, lastPMw: last && last.p_mw, lastQMvar: last && last.q_mvar };
    setData(box, attrs);
    setData(chartNode, attrs);
    if (last) {
      kv(box, [["Latest binding interval", M.span(last.t)],
        ["Output", M.el("span", { id: "output-last-p", text: `${M.num(last.p_mw, 3)} MW` })],
        ["Reactive power", M.el("span", { id: "output-last-q", text: `${M.num(last.q_mvar, 3)} Mvar` })],
        ["LMP at bus " + bus, `${M.num(last.lmp_usd_per_mwh)} $/MWh`],
        ["Binding intervals today", M.el("span", { id: "output-points", text: String(rows.length) })]]);
    } else box.textContent = "No binding interval cleared yet today.";
    M.chart("chart-output", [
      { label: "P, MW", stroke: "#1f77b4", width: 2, scale: "mw" },
      { label: "Q, Mvar", stroke: "#2ca02c", width: 1.5, dash: [5, 3], scale: "mw" },
      { label: "LMP, $/MWh", stroke: "#d62728", width: 1.5, scale: "usd" },
    ], [rows.map((r) => Date.parse(r.t) / 1000), rows.map((r) => r.p_mw), rows.map((r) => r.q_mvar), rows.map((r) => r.lmp_usd_per_mwh)], {
      scales: { mw: { range: (u, lo, hi) => [Math.min(0, lo ?? 0, rating("q_min_mvar") ?? 0), Math.max(hi ?? 0, rating("p_max_mw") ?? 0) * 1.05 || 1] } },
      axes: [{ space: 80 }, { scale: "mw", size: 60, label: "MW, Mvar", labelSize: 20 },
        { scale: "usd", side: 1, size: 60, label: "$/MWh", labelSize: 20, grid: { show: false } }],
    });
    M.fillTable(document.getElementById("output-table"), [...rows].reverse().map((r, k) => ({
      key: r.t, class: k === 0 ? "current" : "",
      cells: [M.span(r.t), M.num(r.p_mw, 4), M.num(r.q_mvar, 4), M.num(r.offered_mw, 4), M.num(r.lmp_usd_per_mwh)] })));
  }

  async function showStorage(clock) {  // a battery's
    const rows = await myBinding(clock);
    const last = rows.at(-1) || null;
    const lo = rating("soc_min_mwh") ?? 0, hi = rating("soc_max_mwh") ?? rating("energy_mwh");
    const box = document.getElementById("soc-now"), chartNode = document.getElementById("chart-soc");
    const attrs = { points: rows.length, lastInterval: last && last.t, lastSocMwh: last && last.soc_mwh,
      socMinMwh: lo, socMaxMwh: hi };
    setData(box, attrs);
    setData(chartNode, attrs);
    if (last) {
      const doing = last.charge_mw > 5e-5 ? `charging ${M.num(last.charge_mw, 3)} MW`
        : last.discharge_mw > 5e-5 ? `discharging ${M.num(last.discharge_mw, 3)} MW` : "idle";
      kv(box, [["Latest binding interval", M.span(last.t)],
        ["State of charge at its end", M.el("span", { id: "soc-last", "data-soc-mwh": last.soc_mwh, text: `${M.num(last.soc_mwh, 3)} MWh` })],
        ["Limits", `${M.num(lo, 3)} to ${M.num(hi, 3)} MWh`],
        ["In the interval", M.el("span", { id: "soc-doing", text: doing })],
        ["Binding intervals today", M.el("span", { id: "soc-points", text: String(rows.length) })]]);
    } else box.textContent = "No binding interval cleared yet today.";
    // The state of charge at each interval's end (its start + 5 min), charging and
    // discharging drawn over the interval (a step ending there). Where the interval before
    // is not among them (the day's first, after a gap), a point at its start begins the step
    // (no state of charge there: the line breaks across a gap).
    const x = [], soc = [], charge = [], discharge = [];
    rows.forEach((r, k) => {
      const t = Date.parse(r.t) / 1000;
      if (k === 0 || Date.parse(rows[k - 1].t) / 1000 + 300 !== t) {
        x.push(t); soc.push(null); charge.push(r.charge_mw); discharge.push(r.discharge_mw);
      }
      x.push(t + 300); soc.push(r.soc_mwh); charge.push(r.charge_mw); discharge.push(r.discharge_mw);
    });
    const step = uPlot.paths.stepped({ align: -1 });
    const most = Math.max(rating("charge_mw") ?? 0, rating("discharge_mw") ?? 0) || 1;
    M.chart("chart-soc", [
      { label: "state of charge, MWh", stroke: "#0b5cad", width: 2.5, scale: "mwh", points: { show: true, size: 6 } },
      { label: "least, MWh", stroke: "#b3261e", width: 1, dash: [6, 4], scale: "mwh", points: { show: false } },
      { label: "most, MWh", stroke: "#b3261e", width: 1, dash: [6, 4], scale: "mwh", points: { show: false } },
      { label: "charge, MW", stroke: "#2ca02c", width: 1.5, fill: "rgba(44,160,44,0.12)", scale: "mw", paths: step, points: { show: false } },
      { label: "discharge, MW", stroke: "#ff7f0e", width: 1.5, fill: "rgba(255,127,14,0.12)", scale: "mw", paths: step, points: { show: false } },
    ], [x, soc, x.map(() => lo), x.map(() => hi), charge, discharge], {
      // The power in the chart's lower half, under the state of charge's limits.
      scales: { mwh: { range: () => [0, (rating("energy_mwh") ?? hi) * 1.05] }, mw: { range: () => [0, most * 2.1] } },
      axes: [{ space: 80 }, { scale: "mwh", size: 60, label: "MWh", labelSize: 20 },
        { scale: "mw", side: 1, size: 60, label: "MW", labelSize: 20, grid: { show: false } }],
    });
    M.fillTable(document.getElementById("storage-table"), [...rows].reverse().map((r, k) => ({
      key: r.t, class: k === 0 ? "current" : "",
      cells: [M.span(r.t), M.num(r.charge_mw, 4), M.num(r.discharge_mw, 4), M.num(r.p_mw, 4), M.num(r.q_mvar, 4), M.num(r.soc_mwh, 4), M.num(r.lmp_usd_per_mwh)] })));
  }

  async function showSettlement() {
    const s = await M.api(`/v1/settlements?day=${today}`);
    document.getElementById("settlement-day").textContent = `· ${today}`;
    const mine = s.participants[0];
    const mwh = (v) => `${M.num(v ?? 0, 4)} MWh`;
    const totals = {
      flexible_load: [["Virtual generation", mwh(mine && mine.virtual_generation_mwh), "settle-virtual"]],
      generator: [["Energy out", mwh(mine && mine.energy_out_mwh), "settle-energy-out"]],
      storage: [["Energy out (discharged)", mwh(mine && mine.energy_out_mwh), "settle-energy-out"],
        ["Energy in (charged)", mwh(mine && mine.energy_in_mwh), "settle-energy-in"]],
    }[kind].concat([["Payment", M.usd(s.payment_usd), "settle-payment"],
      [kind === "storage" ? "Your cost (wear, from your bids)" : "Your cost (from your bids)", M.usd(s.cost_usd), "settle-your"],
      ["Surplus", M.usd(s.surplus_usd), "settle-surplus"]]);
    document.getElementById("settlement-totals").replaceChildren(...totals.flatMap(([k, v, id]) => [M.el("span", { class: "k", text: k }), M.el("span", { id }, v)]));
    const energy = {
      flexible_load: (r) => [M.num(r.virtual_generation_mw, 4)],
      generator: (r) => [M.num(r.p_out_mw * DT_H, 4)],
      storage: (r) => [M.num(r.p_out_mw * DT_H, 4), M.num(r.p_in_mw * DT_H, 4)],
    }[kind];
    const rows = mine ? [...mine.intervals].reverse().slice(0, 48) : [];
    M.fillTable(document.getElementById("settlements-table"), rows.map((r) => ({ key: r.interval_start,
      cells: [M.span(r.interval_start), M.num(r.lmp_usd_per_mwh), ...energy(r), M.usd(r.payment_usd), M.usd(r.cost_usd), M.usd(r.surplus_usd)] })));
  }

  function fillIntervals(clock) {  // the open intervals: the next hour's
    const select = document.getElementById("bid-interval");
    const keep = select.value;
    const first = Date.parse(clock.next_open_interval);
    const opts = [M.el("option", { value: "standing", text: "Standing (every interval without a bid)" })];
    for (let k = 0; k < 12; k++) {
      const iso = new Date(first + k * 300000).toISOString().replace(".000Z", "Z");
      opts.push(M.el("option", { value: iso, text: `${M.span(iso)} (${iso.slice(11, 16)} UTC)` }));
    }
    select.replaceChildren(...opts);
    const known = select.dataset.filled && [...select.options].some((o) => o.value === keep);
    select.value = known ? keep : opts[1].value;  // at first the next open interval
    select.dataset.filled = "1";
  }

  const shows = { flexible_load: () => showDispatch(), generator: showOutput, storage: showStorage };

  async function refresh() {
    const clock = await M.showClock();
    if (!clock) return;
    today = clock.now_local.slice(0, 10);
    fillIntervals(clock);
    await Promise.all([showPrices(), showBids(), shows[kind](clock), showSettlement(), showDayChart(clock)]);
    document.body.dataset.refreshedAt = new Date().toISOString();
  }

  let pending = Promise.resolve();
  const refreshSoon = () => (pending = pending.then(refresh).catch((e) => M.announce("Could not load: " + e.message)));

  /* A generator's steps: rows of two labelled inputs, named as the API's pointers name them
     (segments/0/mw), so that a refusal marks the input it is about. */
  function addStep() {
    const rows = document.getElementById("steps-rows");
    const k = rows.children.length;
    if (k >= MAX_STEPS) return null;
    const mw = M.el("input", { id: `bid-step-${k}-mw`, name: `segments/${k}/mw`, inputmode: "decimal", class: "step-mw" });
    const usd = M.el("input", { id: `bid-step-${k}-usd`, name: `segments/${k}/usd_per_mwh`, inputmode: "decimal", class: "step-usd" });
    rows.append(M.el("div", { class: "step-row", "data-step": k },
      M.el("div", {}, M.el("label", { for: mw.id, text: `Step ${k + 1}, MW` }), mw),
      M.el("div", {}, M.el("label", { for: usd.id, text: `Step ${k + 1}, $/MWh` }), usd)));
    document.getElementById("add-step").disabled = k + 1 >= MAX_STEPS;
    return mw;
  }

  function offerForm() {  // a generator's: quadratic or steps
    const steps = document.getElementById("offer-steps").checked;
    document.getElementById("quadratic-fields").hidden = steps;
    document.getElementById("steps-fields").hidden = !steps;
  }

  const value = (raw) => (raw !== "" && Number.isFinite(Number(raw)) ? Number(raw) : raw);  // the API names what is wrong

  function bodyOf(form) {
    const body = {};
    const take = (name, optional = false) => {
      const raw = form.elements[name].value.trim();
      if (!(optional && raw === "")) body[name] = value(raw);
    };
    if (kind === "flexible_load") {
      for (const name of ["a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw"]) take(name);
    } else if (kind === "generator") {
      if (form.elements.offer_form.value === "steps") {
        body.segments = [];
        for (const row of document.querySelectorAll("#steps-rows .step-row")) {
          const mw = row.querySelector(".step-mw").value.trim(), usd = row.querySelector(".step-usd").value.trim();
          if (mw === "" && usd === "") continue;  // an empty row is no step
          body.segments.push({ mw: value(mw), usd_per_mwh: value(usd) });
        }
      } else {
        for (const name of ["a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h"]) take(name);
      }
      take("p_max_mw", true);
    } else {
      take("b_usd_per_mwh");
      take("soc_target_mwh", true);
    }
    const which = form.elements.interval_start.value;
    if (which === "standing") body.standing = true; else body.interval_start = which;
    return body;
  }

  function fieldOf(form, pointer) {  // the input an error's pointer names (or its group)
    const path = (pointer || "").replace(/^\//, "");
    const parts = path.split("/");
    for (let n = parts.length; n > 0; n--) {
      const input = form.elements.namedItem(parts.slice(0, n).join("/"));
      if (input && input.nodeType === 1) return input;
    }
    return null;
  }

  function labelOf(form, input) {
    if (input.tagName === "FIELDSET") return "Steps";
    const label = input.id && form.querySelector(`label[for="${input.id}"]`);
    return label ? label.textContent.trim() : input.name;
  }

  function unmark(input) {  // back to its own description (a hint), if any
    input.removeAttribute("aria-invalid");
    if (input.dataset.hint) input.setAttribute("aria-describedby", input.dataset.hint);
    else input.removeAttribute("aria-describedby");
  }

  async function postBid(ev) {
    ev.preventDefault();
    const form = ev.target, out = document.getElementById("bid-result");
    for (const input of form.querySelectorAll("[aria-invalid]")) unmark(input);
    const body = bodyOf(form);
    out.className = "";
    out.textContent = "Posting…";
    try {
      const r = await M.api("/v1/bids", { method: "POST", json: body });
      const b = r.bids[0];
      out.className = "ok";
      out.textContent = `Bid #${b.id} accepted ${b.standing ? "as your standing bid" : "for " + M.span(b.interval_start)}.`;
      await showBids();
    } catch (e) {
      out.className = "bad";
      const errs = (e.problem && e.problem.errors) || [];
      const named = [];
      for (const er of errs) {
        const input = fieldOf(form, er.pointer) || (er.parameter ? form.elements.namedItem(er.parameter) : null);
        if (input) {
          input.setAttribute("aria-invalid", "true");
          input.setAttribute("aria-describedby", ["bid-result", input.dataset.hint].filter(Boolean).join(" "));
        }
        named.push(`${input ? labelOf(form, input) : (er.pointer || er.parameter || "")}: ${er.detail}`);
      }
      out.textContent = `Not accepted (${e.status}): ` + (named.length ? named.join("; ") : e.message);
      const bad = form.querySelector("input[aria-invalid], select[aria-invalid], fieldset[aria-invalid] input");
      if (bad) bad.focus();
    }
  }

  const form = document.getElementById("bid-form");
  for (const input of form.querySelectorAll("[aria-describedby]")) input.dataset.hint = input.getAttribute("aria-describedby");
  if (kind === "generator") {
    for (let k = 0; k < 3; k++) addStep();
    document.getElementById("add-step").addEventListener("click", () => { const input = addStep(); if (input) input.focus(); });
    for (const radio of form.querySelectorAll('input[name="offer_form"]')) radio.addEventListener("change", offerForm);
    offerForm();
  }
  form.addEventListener("submit", postBid);
  refreshSoon();
  M.stream({ prices: () => {}, dispatch: (d) => { M.announce(`Run ${d.run_id} cleared ${M.span(d.interval_start)}`); refreshSoon(); } });
  setInterval(M.showClock, 5000);
})();
