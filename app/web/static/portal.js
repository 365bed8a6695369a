/* A participant's portal: its prices, bids (and a form to post one), cleared virtual
   generation and settlement; refreshed by the event stream's prices and dispatch. */
"use strict";

(() => {
  const M = Market;
  const bus = Number(document.body.dataset.bus);
  const fields = ["interval_start", "a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw"];
  let today = null;

  function kind(binding, stale) {
    const out = [M.badge(binding ? "binding" : "advisory")];
    if (stale) out.push(M.badge("stale"));
    return M.el("span", {}, ...out);
  }

  async function showPrices() {
    const p = await M.api(`/v1/prices?bus=${bus}`);
    M.fillTable(document.getElementById("prices-table"), p.items.map((r) => ({
      key: r.interval_start, class: r.binding ? "current" : "",
      cells: [M.span(r.interval_start), M.num(r.lmp_usd_per_mwh), kind(r.binding, r.stale)] })));
  }

  async function showDayChart(clock) {
    const now = Date.parse(clock.now);
    const start = new Date(now - 24 * 3600e3).toISOString();
    const end = new Date(now + 3 * 3600e3).toISOString();
    const p = await M.api(`/v1/prices?bus=${bus}&start=${encodeURIComponent(start)}&end=${encodeURIComponent(end)}&limit=10000`);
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
    M.fillTable(document.getElementById("bids-table"), b.items.map((r) => ({
      key: r.id, class: "bid",
      cells: [`#${r.id}`, r.standing ? "standing" : M.span(r.interval_start), M.num(r.a_usd_per_mw2h),
        r.segments ? steps(r) : M.num(r.b_usd_per_mwh), M.num(r.c_usd_per_h), M.num(offered(r), 3),
        M.badge(r.status === "active" ? "binding" : "advisory", r.status)] })));
  }

  async function showDispatch() {
    const d = await M.api("/v1/dispatch");
    const rows = [];
    for (const it of d.items) {
      for (const v of it.virtual_generation) {
        rows.push({ key: it.interval_start, class: it.binding ? "current" : "",
          cells: [M.span(it.interval_start), M.num(v.p_mw, 4), M.num(v.offered_mw, 4), M.num(v.lmp_usd_per_mwh), kind(it.binding, it.stale)] });
      }
    }
    M.fillTable(document.getElementById("vg-table"), rows);
  }

  async function showSettlement() {
    const s = await M.api(`/v1/settlements?day=${today}`);
    document.getElementById("settlement-day").textContent = `· ${today}`;
    const mine = s.participants[0];
    const totals = [["Virtual generation", `${M.num(mine ? mine.virtual_generation_mwh : 0, 4)} MWh`],
      ["Payment", M.usd(s.payment_usd)], ["Your cost (from your bids)", M.usd(s.cost_usd)], ["Surplus", M.usd(s.surplus_usd)]];
    document.getElementById("settlement-totals").replaceChildren(...totals.flatMap(([k, v]) => [M.el("span", { class: "k", text: k }), M.el("span", { id: "settle-" + k.split(" ")[0].toLowerCase() }, v)]));
    const rows = mine ? [...mine.intervals].reverse().slice(0, 48) : [];
    M.fillTable(document.getElementById("settlements-table"), rows.map((r) => [M.span(r.interval_start),
      M.num(r.lmp_usd_per_mwh), M.num(r.virtual_generation_mw, 4), M.usd(r.payment_usd), M.usd(r.cost_usd), M.usd(r.surplus_usd)]));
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

  async function refresh() {
    const clock = await M.showClock();
    if (!clock) return;
    today = clock.now_local.slice(0, 10);
    fillIntervals(clock);
    await Promise.all([showPrices(), showBids(), showDispatch(), showSettlement(), showDayChart(clock)]);
    document.body.dataset.refreshedAt = new Date().toISOString();
  }

  let pending = Promise.resolve();
  const refreshSoon = () => (pending = pending.then(refresh).catch((e) => M.announce("Could not load: " + e.message)));

  async function postBid(ev) {
    ev.preventDefault();
    const form = ev.target, out = document.getElementById("bid-result");
    for (const input of form.querySelectorAll("[aria-invalid]")) { input.removeAttribute("aria-invalid"); input.removeAttribute("aria-describedby"); }
    const body = {};
    for (const name of fields.slice(1)) {
      const raw = form.elements[name].value.trim();
      body[name] = raw !== "" && Number.isFinite(Number(raw)) ? Number(raw) : raw;  // the API names what is wrong
    }
    const which = form.elements.interval_start.value;
    if (which === "standing") body.standing = true; else body.interval_start = which;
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
        const name = (er.pointer || "").replace(/^\//, "").split("/")[0] || (er.parameter || "");
        const input = form.elements[name];
        if (input) { input.setAttribute("aria-invalid", "true"); input.setAttribute("aria-describedby", "bid-result"); }
        const label = input ? form.querySelector(`label[for="${input.id}"]`).textContent : name;
        named.push(`${label}: ${er.detail}`);
      }
      out.textContent = `Not accepted (${e.status}): ` + (named.length ? named.join("; ") : e.message);
      const bad = form.querySelector("[aria-invalid]");
      if (bad) bad.focus();
    }
  }

  document.getElementById("bid-form").addEventListener("submit", postBid);
  refreshSoon();
  M.stream({ prices: () => {}, dispatch: (d) => { M.announce(`Run ${d.run_id} cleared ${M.span(d.interval_start)}`); refreshSoon(); } });
  setInterval(M.showClock, 5000);
})();
