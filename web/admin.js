// The admin page: progress, the annotation table with filters and bulk review, statistics, agreement, export,
// users and studies. All data comes from /api/admin/...; every string from the store goes in via textContent.
import { $, $$, Player, api, clearToken, el, fetchImage, setToken, takeTokenFromUrl, toast } from "./common.js";

const TOKEN_KEY = "lorel.admin.token";
const state = { token: null, config: null, datasets: [], page: 0, pageSize: 50, total: 0, selected: new Set(),
                filters: {}, users: [], qcSort: "own_score", qcDesc: false, studies: [] };
const call = (method, path, body) => api(state.token, method, path, body);
const fmtTime = (iso) => new Date(iso).toLocaleString();

// --- tabs ------------------------------------------------------------------------------------------------------
function showTab(name) {
  for (const b of $$("#tabs button")) b.classList.toggle("active", b.dataset.tab === name);
  for (const p of $$("[data-pane]")) p.classList.toggle("hidden", p.dataset.pane !== name);
  const load = { overview: loadDatasets, annotations: loadAnnotations, stats: loadStats, export: loadExports,
                 people: loadPeople, checks: loadChecks }[name];
  if (load) load().catch((e) => toast(e.message, "error"));
}

// --- datasets --------------------------------------------------------------------------------------------------
async function loadDatasets() {
  state.datasets = await call("GET", "/api/admin/datasets");
  const target = state.config.annotations_per_episode;
  const box = $("#datasets");
  box.replaceChildren();
  const legend = $("#legend");
  legend.replaceChildren();
  for (let k = 0; k <= target; k++) {
    const cls = k === target ? "l2" : k === 0 ? "l0" : "l1";
    legend.append(el("span", {}, el("i", { class: cls }), `${k} human label${k === 1 ? "" : "s"}`));
  }
  for (const d of state.datasets) {
    const stack = el("div", { class: "stack", title: "episodes by number of human labels" });
    for (let k = 0; k <= target; k++) {
      const n = d.by_human_labels[String(k)] || 0;
      const seg = el("div", { class: k === target ? "l2" : k === 0 ? "l0" : "l1", title: `${n} with ${k}` });
      seg.style.width = `${d.episodes ? (100 * n) / d.episodes : 0}%`;
      stack.append(seg);
    }
    const counts = Object.entries(d.by_human_labels).map(([k, n]) => `${n} with ${k}`).join(" · ");
    const toggle = el("button", { type: "button", text: d.open_for_labelling ? "Close for labelling" : "Open for labelling",
      onclick: async () => {
        await call("PATCH", `/api/admin/datasets/${d.id}`, { open_for_labelling: !d.open_for_labelling });
        loadDatasets();
      } });
    box.append(el("div", { class: "card", "data-dataset": d.name },
      el("h3", { text: d.name }),
      el("div", { class: "small muted", text: d.description || "" }),
      el("div", { class: "small" }, `${d.episodes} episodes · ${d.complete} complete (${target} labels) · `,
        `${d.live_leases} being labelled now`),
      stack,
      el("div", { class: "small muted", text: counts }),
      el("div", { class: "small muted", text: `${d.procedural_labels} procedural labels · ` +
        (d.open_for_labelling ? "open for labelling" : "closed for labelling") }),
      toggle));
  }
  if (!state.datasets.length) box.append(el("p", { class: "muted", text: "No datasets yet: run `lorel ingest DIR`." }));
  for (const sel of $$(".ds-select")) {
    const keep = sel.value;
    const first = sel.required ? [] : [sel.options[0]];
    sel.replaceChildren(...first, ...state.datasets.map((d) => el("option", { value: d.id, text: d.name })));
    if (keep) sel.value = keep;
  }
}

// --- annotations -----------------------------------------------------------------------------------------------
function filterQuery() {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(state.filters)) if (v !== "" && v !== null && v !== undefined) q.set(k, v);
  return q;
}

async function loadAnnotations() {
  if (!state.users.length) await loadUsersList();
  const q = filterQuery();
  q.set("limit", state.pageSize);
  q.set("offset", state.page * state.pageSize);
  const r = await call("GET", `/api/admin/annotations?${q}`);
  state.total = r.total;
  const tbody = $("#ann-table tbody");
  tbody.replaceChildren();
  for (const a of r.items) {
    const box = el("input", { type: "checkbox", "aria-label": `select ${a.id}` });
    box.checked = state.selected.has(a.id);
    box.addEventListener("change", () => { box.checked ? state.selected.add(a.id) : state.selected.delete(a.id); showSel(); });
    const badges = el("td", { class: "badges" });
    if (a.did_nothing) badges.append(el("span", { class: "badge dn", text: "did nothing" }));
    if (a.cant_tell) badges.append(el("span", { class: "badge ct", text: "can't tell" }));
    if (a.nothing_phrase) badges.append(el("span", { class: "badge np", text: "nothing phrase" }));
    if (a.source === "procedural") badges.append(el("span", { class: "badge pr", text: "procedural" }));
    if (a.excluded) badges.append(el("span", { class: "badge ex", text: "excluded" }));
    const ep = el("a", { href: "#", text: a.episode_key, onclick: (e) => { e.preventDefault(); preview(a.episode_id); } });
    tbody.append(el("tr", { class: a.excluded ? "excluded" : "", "data-id": a.id },
      el("td", { class: "sel" }, box), el("td", { class: "num", text: a.id }), el("td", {}, ep),
      el("td", { text: a.annotator }), el("td", { class: "text", text: a.instruction }), badges,
      el("td", { class: "num", text: a.time_spent_ms === null ? "" : (a.time_spent_ms / 1000).toFixed(1) }),
      el("td", { class: "small", text: fmtTime(a.created_at) })));
  }
  if (!r.items.length) tbody.append(el("tr", {}, el("td", { colspan: 8, class: "muted", text: "No annotations match." })));
  const from = r.total ? state.page * state.pageSize + 1 : 0;
  $("#pg-info").textContent = `${from}–${state.page * state.pageSize + r.items.length} of ${r.total}`;
  $("#pg-prev").disabled = state.page === 0;
  $("#pg-next").disabled = (state.page + 1) * state.pageSize >= r.total;
  $("#sel-page").checked = false;
  showSel();
}

function showSel() { $("#sel-count").textContent = `${state.selected.size} selected`; }

async function review(action) {
  const reason = $("#reason").value.trim();
  if (!state.selected.size) { toast("Select annotations first.", "error"); return; }
  if (!reason) { toast("Give a reason (kept with the change).", "error"); $("#reason").focus(); return; }
  const r = await call("POST", "/api/admin/annotations/review", { action, ids: [...state.selected], reason });
  toast(`${action === "exclude" ? "Excluded" : "Restored"} ${r.changed} (${r.unchanged} already were)`);
  state.selected.clear();
  await loadAnnotations();
}

// --- statistics ------------------------------------------------------------------------------------------------
async function loadStats() {
  const q = new URLSearchParams({ limit: 25 });
  if ($("#st-ds").value) q.set("dataset_id", $("#st-ds").value);
  if ($("#st-src").value) q.set("source", $("#st-src").value);
  const [top, people] = await Promise.all([call("GET", `/api/admin/stats/instructions?${q}`),
    call("GET", `/api/admin/stats/annotators${$("#st-ds").value ? `?dataset_id=${$("#st-ds").value}` : ""}`)]);
  const chart = $("#chart");
  chart.replaceChildren();
  const max = Math.max(1, ...top.map((t) => t.count));
  for (const t of top) {
    const bar = el("div", { class: "bar" });
    bar.style.width = `${(100 * t.count) / max}%`;
    chart.append(el("div", { class: "lbl", title: t.instruction, text: t.instruction }), el("div", {}, bar),
                 el("div", { class: "n", text: t.count }));
  }
  if (!top.length) chart.append(el("p", { class: "muted", text: "No labels yet." }));
  const tb = $("#annotators-table tbody");
  tb.replaceChildren(...people.map((p) => el("tr", {},
    el("td", { text: p.annotator }), el("td", { text: p.role + (p.platform ? ` (${p.platform})` : "") }),
    el("td", { class: "num", text: p.labels }), el("td", { class: "num", text: p.did_nothing }),
    el("td", { class: "num", text: p.cant_tell }), el("td", { class: "num", text: p.excluded }),
    el("td", { class: "num", text: p.median_time_s === null ? "" : p.median_time_s.toFixed(1) }))));
}

async function loadAgreement() {
  const q = new URLSearchParams({ limit: 100 });
  if ($("#ag-ds").value) q.set("dataset_id", $("#ag-ds").value);
  $("#ag-load").disabled = true;
  try {
    const rows = await call("GET", `/api/admin/agreement?${q}`);
    const tb = $("#agreement-table tbody");
    tb.replaceChildren(...rows.map((r) => el("tr", {},
      el("td", { class: "num", text: r.similarity.toFixed(3) }),
      el("td", {}, el("a", { href: "#", text: r.episode_key, onclick: (e) => { e.preventDefault(); preview(r.episode_id); } })),
      el("td", { class: "text" }, ...r.labels.map((l) => el("div", {},
        el("b", { text: `${l.annotator}: ` }), l.instruction || "",
        l.did_nothing ? el("span", { class: "badge dn", text: "did nothing" }) : null,
        l.cant_tell ? el("span", { class: "badge ct", text: "can't tell" }) : null))))));
    if (!rows.length) tb.append(el("tr", {}, el("td", { colspan: 3, class: "muted", text: "No episode has two kept labels yet." })));
  } finally { $("#ag-load").disabled = false; }
}

// --- checks: flagged labels, gold agreement, study options ----------------------------------------------------------
// First and last frame of each camera, cut from the episode's frame sheet (column 0 and column T-1).
async function drawEnds(canvas, row) {
  const sheet = await fetchImage(state.token, row.frames_url);
  const w = row.frame_width, h = row.frame_height, k = 2;
  canvas.width = 2 * w * k + 4;
  canvas.height = row.views * h * k;
  const g = canvas.getContext("2d");
  g.imageSmoothingEnabled = false;
  for (let v = 0; v < row.views; v++) {
    g.drawImage(sheet, 0, v * h, w, h, 0, v * h * k, w * k, h * k);
    g.drawImage(sheet, (row.num_frames - 1) * w, v * h, w, h, w * k + 4, v * h * k, w * k, h * k);
  }
  canvas.dataset.drawn = "1";
}

async function loadFlags() {
  const q = new URLSearchParams({ threshold: $("#qc-threshold").value || "0.5", margin: $("#qc-margin").value || "0.3",
    flagged: $("#qc-flagged").checked, sort: state.qcSort, desc: state.qcDesc, limit: 100 });
  if ($("#qc-ds").value) q.set("dataset_id", $("#qc-ds").value);
  const r = await call("GET", `/api/admin/qc/labels?${q}`);
  $("#qc-summary").textContent = r.model ? `${r.flagged} of ${r.total} scored labels flagged (model ${r.model})`
    : "No scores yet: run `lorel qc score --checkpoint RUN`.";
  for (const th of $$("#qc-table th[data-sort]")) {
    th.classList.toggle("sorted", th.dataset.sort === state.qcSort);
    th.dataset.dir = th.dataset.sort === state.qcSort ? (state.qcDesc ? "desc" : "asc") : "";
  }
  const tb = $("#qc-table tbody");
  tb.replaceChildren();
  for (const it of r.items) {
    const canvas = el("canvas", { class: "ends", "aria-label": `first and last frame of ${it.episode_key}` });
    const ep = el("a", { href: "#", text: it.episode_key, onclick: (e) => { e.preventDefault(); preview(it.episode_id); } });
    tb.append(el("tr", { "data-id": it.annotation_id, class: it.excluded ? "excluded" : "" },
      el("td", {}, canvas, el("div", { class: "small" }, ep)),
      el("td", { class: "num", text: it.annotation_id }), el("td", { text: it.annotator }),
      el("td", { class: "text", text: it.instruction }),
      el("td", { class: "num", text: it.own_score.toFixed(3) }),
      el("td", { class: "num", text: it.other_max.toFixed(3), title: `episode ${it.other_episode_id}` }),
      el("td", { class: "num", text: (it.other_max - it.own_score).toFixed(3) }),
      el("td", { class: "badges" }, ...it.reasons.map((x) => el("span", { class: "badge np", text: x })))));
    drawEnds(canvas, it).catch((e) => toast(e.message, "error"));
  }
  if (!r.items.length) tb.append(el("tr", {}, el("td", { colspan: 8, class: "muted", text: "No labels to show." })));
}

async function loadGold() {
  const [rows, gold] = await Promise.all([call("GET", "/api/admin/gold/annotators"), call("GET", "/api/admin/gold")]);
  $("#gold-count").textContent = `${gold.length} gold episode${gold.length === 1 ? "" : "s"}`;
  const tb = $("#gold-table tbody");
  tb.replaceChildren(...rows.map((r) => el("tr", { "data-annotator": r.annotator_id, class: r.paused ? "excluded" : "" },
    el("td", { text: r.annotator }), el("td", { text: r.platform || "" }), el("td", { class: "num", text: r.gold_labels }),
    el("td", { class: "num", text: r.mean_similarity.toFixed(3) }), el("td", { class: "num", text: r.min_similarity.toFixed(3) }),
    el("td", { class: "num", text: r.mean_reward === null ? "" : r.mean_reward.toFixed(3) }),
    el("td", {}, r.paused ? el("span", { class: "badge ex", text: "paused" }) : "active"))));
  if (!rows.length) tb.append(el("tr", {}, el("td", { colspan: 7, class: "muted", text: "No labels on gold episodes yet." })));
}

async function loadStudyChecks() {
  state.studies = await call("GET", "/api/admin/studies");
  const sel = $("#sc-study");
  const keep = sel.value;
  sel.replaceChildren(...state.studies.map((s) => el("option", { value: s.id, text: s.name })));
  if (keep) sel.value = keep;
  await showStudyChecks();
}

async function showStudyChecks() {
  const id = $("#sc-study").value;
  if (!id) { $("#sc-now").textContent = "no studies yet"; return; }
  const c = await call("GET", `/api/admin/studies/${id}/checks`);
  $("#sc-now").textContent = `now: gold rate ${c.gold_rate}, pause below ${c.gold_pause_below ?? "none"}, ` +
    `min ${c.gold_min_labels}, order ${c.label_order ?? "the service's"}`;
}

async function loadChecks() {
  if (!state.datasets.length) await loadDatasets();
  await Promise.all([loadFlags(), loadGold(), loadStudyChecks()]);
}

// --- export ----------------------------------------------------------------------------------------------------
async function loadExports() {
  if (!state.datasets.length) await loadDatasets();
  const rows = await call("GET", "/api/admin/exports");
  const name = Object.fromEntries(state.datasets.map((d) => [d.id, d.name]));
  $("#exports-table tbody").replaceChildren(...rows.map((x) => el("tr", {},
    el("td", { class: "num", text: x.id }), el("td", { class: "small", text: fmtTime(x.created_at) }),
    el("td", { text: x.created_by }), el("td", { text: name[x.dataset_id] || x.dataset_id }),
    el("td", { class: "num", text: x.counts.episodes }), el("td", { class: "num", text: x.counts.labels }),
    el("td", { class: "small", text: x.content_hash.slice(0, 12) }), el("td", { class: "small text", text: x.path }),
    el("td", {}, el("button", { type: "button", text: "Write LeRobot", "data-export": x.id,
      onclick: (e) => lerobot(x.id, e.target).catch((err) => toast(err.message, "error")) })))));
}

// The export's LeRobot v3 dataset, written beside its snapshot (once; a second click shows where it is).
async function lerobot(id, button) {
  button.disabled = true;
  try {
    const r = await call("POST", `/api/admin/exports/${id}/lerobot`);
    const out = $("#export-result");
    out.classList.remove("hidden");
    out.textContent = JSON.stringify(r, null, 2);
    toast(r.created ? `LeRobot dataset written: ${r.episodes} episode(s)` : "This export's LeRobot dataset exists already");
  } finally { button.disabled = false; }
}

async function doExport(e) {
  e.preventDefault();
  const f = new FormData(e.target);
  const sources = ["human", "procedural"].filter((s) => f.get(`src_${s}`));
  const body = { dataset_id: Number(f.get("dataset_id")), filters: { sources,
    drop_did_nothing: !!f.get("drop_did_nothing"), drop_cant_tell: !!f.get("drop_cant_tell"),
    drop_nothing_phrases: !!f.get("drop_nothing_phrases"), episodes: f.get("episodes") } };
  if (f.get("name")) body.name = f.get("name");
  $("#b-export").disabled = true;
  try {
    const r = await call("POST", "/api/admin/exports", body);
    const out = $("#export-result");
    out.classList.remove("hidden");
    out.textContent = JSON.stringify({ path: r.path, counts: r.counts, content_hash: r.content_hash, filters: r.filters }, null, 2);
    out.dataset.path = r.path;
    toast(`Exported ${r.counts.episodes} episode(s), ${r.counts.labels} label(s)`);
    await loadExports();
  } finally { $("#b-export").disabled = false; }
}

// --- people ----------------------------------------------------------------------------------------------------
async function loadUsersList() {
  state.users = await call("GET", "/api/admin/users");
  const sel = $("#f-annotator");
  const keep = sel.value;
  sel.replaceChildren(el("option", { value: "", text: "all" }),
    ...state.users.map((u) => el("option", { value: u.id, text: u.name })));
  sel.value = keep;
}

async function loadPeople() {
  await loadUsersList();
  if (!state.datasets.length) await loadDatasets();
  $("#users-table tbody").replaceChildren(...state.users.map((u) => el("tr", {},
    el("td", { class: "num", text: u.id }), el("td", { text: u.name }), el("td", { text: u.role }),
    el("td", { text: u.platform || "" }), el("td", { class: "num", text: u.labels }),
    el("td", {}, u.name === "procedural" ? "" : el("button", { type: "button", text: "New sign-in link",
      onclick: async () => { const r = await call("POST", `/api/admin/users/${u.id}/token`); showLink("#user-result", r.sign_in_url); } })))));
  const studies = await call("GET", "/api/admin/studies");
  const name = Object.fromEntries(state.datasets.map((d) => [d.id, d.name]));
  $("#studies-table tbody").replaceChildren(...studies.map((s) => el("tr", {},
    el("td", { text: s.name }), el("td", { text: s.platform }), el("td", { text: s.dataset_id ? name[s.dataset_id] : "any" }),
    el("td", { class: "num", text: s.episodes_per_worker }), el("td", { text: s.completion_code }))));
}

function showLink(sel, url) {
  const box = $(sel);
  box.classList.remove("hidden");
  box.textContent = url;
}

// --- episode preview -------------------------------------------------------------------------------------------
const pv = new Player($("#pv-views"), { onFrame: (i, p) => {
  $("#pv-frame").textContent = `frame ${i + 1} / ${p.numFrames}`;
  $("#pv-play").textContent = p.playing ? "Pause" : "Play";
} });

async function preview(episodeId) {
  try {
    const ep = await call("GET", `/api/episodes/${episodeId}`);
    $("#preview").showModal();
    await pv.load(state.token, ep, Math.min(window.innerWidth - 80, 800));
    pv.play();
  } catch (e) { toast(e.message, "error"); }
}

// --- start -----------------------------------------------------------------------------------------------------
function wire() {
  for (const b of $$("#tabs button")) b.addEventListener("click", () => showTab(b.dataset.tab));
  $("#filters").addEventListener("submit", (e) => {
    e.preventDefault();
    state.filters = Object.fromEntries(new FormData(e.target));
    state.page = 0;
    state.selected.clear();
    loadAnnotations().catch((err) => toast(err.message, "error"));
  });
  $("#pg-prev").addEventListener("click", () => { state.page = Math.max(0, state.page - 1); loadAnnotations(); });
  $("#pg-next").addEventListener("click", () => { state.page += 1; loadAnnotations(); });
  $("#sel-page").addEventListener("change", (e) => {
    for (const box of $$("#ann-table tbody input[type=checkbox]")) {
      box.checked = e.target.checked;
      const id = Number(box.closest("tr").dataset.id);
      e.target.checked ? state.selected.add(id) : state.selected.delete(id);
    }
    showSel();
  });
  $("#sel-all-matching").addEventListener("click", async () => {
    const ids = await call("GET", `/api/admin/annotations/ids?${filterQuery()}`);
    ids.forEach((i) => state.selected.add(i));
    for (const box of $$("#ann-table tbody input[type=checkbox]")) box.checked = true;
    showSel();
  });
  $("#sel-none").addEventListener("click", () => { state.selected.clear(); loadAnnotations(); });
  $("#b-exclude").addEventListener("click", () => review("exclude").catch((e) => toast(e.message, "error")));
  $("#b-restore").addEventListener("click", () => review("restore").catch((e) => toast(e.message, "error")));
  $("#st-ds").addEventListener("change", () => loadStats());
  $("#st-src").addEventListener("change", () => loadStats());
  $("#ag-load").addEventListener("click", () => loadAgreement().catch((e) => toast(e.message, "error")));
  $("#qc-form").addEventListener("submit", (e) => { e.preventDefault(); loadFlags().catch((err) => toast(err.message, "error")); });
  for (const th of $$("#qc-table th[data-sort]")) {
    th.addEventListener("click", () => {
      state.qcDesc = state.qcSort === th.dataset.sort ? !state.qcDesc : false;
      state.qcSort = th.dataset.sort;
      loadFlags().catch((err) => toast(err.message, "error"));
    });
  }
  $("#gold-add").addEventListener("submit", async (e) => {
    e.preventDefault();
    const f = Object.fromEntries(new FormData(e.target));
    try {
      const r = await call("POST", "/api/admin/gold", { dataset_id: Number(f.dataset_id), count: Number(f.count) });
      toast(`${r.added} episode(s) marked gold; ${r.gold_episodes} in all`);
      await loadGold();
    } catch (err) { toast(err.message, "error"); }
  });
  $("#sc-study").addEventListener("change", () => showStudyChecks().catch((e) => toast(e.message, "error")));
  $("#study-checks").addEventListener("submit", async (e) => {
    e.preventDefault();
    const f = Object.fromEntries(new FormData(e.target));
    const body = {};
    if (f.gold_rate !== "") body.gold_rate = Number(f.gold_rate);
    if (f.gold_pause_below !== "") body.gold_pause_below = Number(f.gold_pause_below);
    if (f.gold_min_labels !== "") body.gold_min_labels = Number(f.gold_min_labels);
    if (f.label_order) body.label_order = f.label_order;
    try {
      await call("PATCH", `/api/admin/studies/${f.study_id}/checks`, body);
      toast("Study options saved");
      await Promise.all([showStudyChecks(), loadGold()]);
    } catch (err) { toast(err.message, "error"); }
  });
  $("#export-form").addEventListener("submit", (e) => doExport(e).catch((err) => toast(err.message, "error")));
  $("#user-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    try {
      const r = await call("POST", "/api/admin/users", Object.fromEntries(new FormData(e.target)));
      showLink("#user-result", r.sign_in_url);
      e.target.reset();
      await loadPeople();
    } catch (err) { toast(err.message, "error"); }
  });
  $("#study-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const f = Object.fromEntries(new FormData(e.target));
    const body = { name: f.name, platform: f.platform, episodes_per_worker: Number(f.episodes_per_worker) };
    if (f.dataset_id) body.dataset_id = Number(f.dataset_id);
    if (f.completion_code) body.completion_code = f.completion_code;
    try {
      const r = await call("POST", "/api/admin/studies", body);
      showLink("#study-result", `Study link (shown once): ${r.link}`);
      e.target.reset();
      await loadPeople();
    } catch (err) { toast(err.message, "error"); }
  });
  $("#pv-play").addEventListener("click", () => pv.toggle());
  $("#pv-close").addEventListener("click", () => { pv.stop(); $("#preview").close(); });
  $("#signin-form").addEventListener("submit", (e) => {
    e.preventDefault();
    setToken($("#signin-token").value.trim(), TOKEN_KEY);
    start();
  });
}

async function start() {
  state.token = takeTokenFromUrl(TOKEN_KEY);
  if (!state.token) { $("#signin").classList.remove("hidden"); return; }
  try {
    const me = await call("GET", "/api/me");
    if (me.user.role !== "admin") throw Object.assign(new Error("this token belongs to an annotator, not an admin"), { status: 403 });
    state.config = await call("GET", "/api/admin/config");
    $("#who").textContent = `signed in as ${me.user.name} · ${state.config.database}`;
    $("#signin").classList.add("hidden");
    $("#app").classList.remove("hidden");
    await loadDatasets();
  } catch (e) {
    if (e.status === 401 || e.status === 403) { clearToken(TOKEN_KEY); $("#signin").classList.remove("hidden"); }
    toast(e.message, "error");
  }
}

wire();
start();
