// The annotator page: sign in (link token or crowd study), play the episode, submit labels, next episode.
import { $, ApiError, Player, api, clearToken, el, safeUrl, setToken, takeTokenFromUrl, toast } from "./common.js";

const params = new URLSearchParams(location.search);
// Crowd platforms: Mechanical Turk passes workerId/assignmentId/hitId/turkSubmitTo, Prolific PROLIFIC_PID/STUDY_ID/
// SESSION_ID; anything else may use worker_id/assignment_id/return_url.
const crowd = {
  study: params.get("study"),
  worker: params.get("workerId") || params.get("PROLIFIC_PID") || params.get("worker_id"),
  assignment: params.get("assignmentId") || params.get("SESSION_ID") || params.get("assignment_id"),
  turkSubmitTo: params.get("turkSubmitTo"),
  returnUrl: params.get("returnUrl") || params.get("return_url"),
  prolific: params.has("PROLIFIC_PID"),
};

const state = { token: null, me: null, task: null, busy: false, maxChars: 1000, progress: null };

// Robot episodes keep their recorded images (EpisodeOut.source_resolution): annotators watch those, every
// camera on the same frame clock as the sheet player, one decoded image per frame so stepping stays exact.
// Without them, or with "model view" ticked, the base player shows what the models see.
class SourcePlayer extends Player {
  async load(token, episode, maxWidth) {
    for (const img of this.images || []) URL.revokeObjectURL(img.src);  // the last episode's images
    this.images = null;
    this.lastArgs = [token, episode, maxWidth];
    const res = episode.source_resolution;
    const useSource = res && episode.cameras.every((c) => res[c]) && !$("#model-view").checked;
    $("#view-toggle").classList.toggle("hidden", !res);
    if (!useSource) {
      await super.load(token, episode, maxWidth);
      this.container.dataset.resolution = "model";
      return;
    }
    this.stop();
    this.episode = episode;
    this.fps = episode.playback_fps;
    const urls = episode.cameras.map((cam) => [...Array(episode.num_frames).keys()].map((i) =>
      episode.source_url.replace("{camera}", encodeURIComponent(cam)).replace("{frame}", String(i))));
    this.images = await loadAll(token, urls.flat(), 6);
    const n = episode.cameras.length, cols = n > 1 ? 2 : 1;
    const room = Math.floor((maxWidth - 12 * (cols - 1)) / cols);
    this.container.replaceChildren();
    this.canvases = episode.cameras.map((cam) => {
      const [w, h] = res[cam];
      const c = el("canvas", { width: w, height: h, class: "source", "aria-label": `camera ${cam}`,
                               "data-source": `${w}x${h}` });
      c.style.width = `${Math.min(w, room)}px`;
      this.container.append(el("div", { class: "view" }, c, el("span", { class: "cam", text: `${cam} · ${w}×${h}` })));
      return c;
    });
    this.container.dataset.resolution = "source";
    this.seek(0);
  }

  draw() {
    if (!this.images) { super.draw(); return; }
    const nf = this.numFrames;
    this.canvases.forEach((c, v) => c.getContext("2d").drawImage(this.images[v * nf + this.frame], 0, 0));
    this.container.dataset.frame = String(this.frame);
    this.onFrame(this.frame, this);
  }
}

// Fetches (with the token) and decodes every image before playing, a few requests at a time.
async function loadAll(token, urls, parallel) {
  const out = new Array(urls.length);
  let next = 0;
  async function worker() {
    while (next < urls.length) {
      const i = next++;
      const res = await fetch(urls[i], { headers: { Authorization: `Bearer ${token}` } });
      if (!res.ok) throw new ApiError(res.status, `could not load the video (${res.status})`);
      const img = new Image();
      img.src = URL.createObjectURL(await res.blob());
      await img.decode();
      out[i] = img;
    }
  }
  await Promise.all(Array.from({ length: parallel }, worker));
  return out;
}

const player = new SourcePlayer($("#views"), { onFrame: showFrame });

function show(id) {
  for (const s of ["signin", "preview", "work", "done"]) $(`#${s}`).classList.toggle("hidden", s !== id);
}

function showFrame(i, p) {
  $("#scrub").max = String(Math.max(0, p.numFrames - 1));
  $("#scrub").value = String(i);
  $("#frameno").textContent = `frame ${i + 1} / ${p.numFrames}`;
  $("#b-play").textContent = p.playing ? "Pause" : "Play";
  $("#speed").value = String(p.speed);
  $("#loop").checked = p.loop;
}

function showProgress(pr) {
  state.progress = pr;
  const goal = pr.goal;
  $("#progress-text").textContent = goal
    ? `${pr.done} of ${goal} episodes labelled`
    : `${pr.done} labelled · ${pr.available} more available`;
  const frac = goal ? pr.done / goal : pr.done / Math.max(1, pr.done + pr.available);
  $("#progress-bar").style.width = `${Math.min(100, Math.round(frac * 100))}%`;
}

async function signIn() {
  if (crowd.study) {
    if (!crowd.worker) throw new ApiError(400, "this study link lacks a worker id");
    if (crowd.assignment === "ASSIGNMENT_ID_NOT_AVAILABLE") { show("preview"); return false; }
    state.token = await crowdSession(false);
  } else {
    state.token = takeTokenFromUrl();
  }
  if (!state.token) { show("signin"); return false; }
  try {
    state.me = await api(state.token, "GET", "/api/me");
  } catch (e) {
    if (e.status !== 401) throw e;
    if (crowd.study) {  // the session ended (expired): one new one, with this browser's secret
      state.token = await crowdSession(true);
      state.me = await api(state.token, "GET", "/api/me");
    } else { clearToken(); show("signin"); toast(e.message, "error"); return false; }
  }
  state.maxChars = state.me.max_instruction_chars;
  $("#instruction").maxLength = state.maxChars;
  $("#who").textContent = `signed in as ${state.me.user.name}`;
  showProgress(state.me.progress);
  return true;
}

// A worker id signs in without a secret only once: the first visit's answer carries a secret that this browser
// keeps (localStorage, across sessions) and shows at every later sign-in of that id.
async function crowdSession(renew) {
  const key = `lorel.crowd.${crowd.study}.${crowd.worker}`;
  const secretKey = `lorel.crowd.secret.${crowd.worker}`;
  let token = renew ? null : sessionStorage.getItem(key);
  if (!token) {
    const s = await api(null, "POST", "/api/crowd/session",
      { study: crowd.study, worker_id: crowd.worker, assignment_id: crowd.assignment || null,
        secret: localStorage.getItem(secretKey) });
    if (s.secret) localStorage.setItem(secretKey, s.secret);
    token = s.token;
    sessionStorage.setItem(key, token);
  }
  return token;
}

async function nextTask() {
  const body = crowd.assignment ? { external_assignment_id: crowd.assignment } : {};
  const r = await api(state.token, "POST", "/api/tasks/next", body);
  showProgress(r.progress);
  if (!r.task) { finish(r.message, r.progress); return; }
  state.task = r.task;
  show("work");
  $("#instruction").value = "";
  updateCount();
  const width = $("#views").clientWidth || 640;
  await player.load(state.token, r.task.episode, Math.min(width, 900));
  player.play();
  document.body.dataset.episode = String(r.task.episode.id);
}

function finish(message, pr) {
  show("done");
  player.stop();
  $("#done-message").textContent = message || "";
  const code = pr && pr.completion_code;
  $("#done-code-wrap").classList.toggle("hidden", !code);
  $("#done-code").textContent = code || "";
  const ret = $("#done-return");
  ret.replaceChildren();
  if (!code) return;
  const turk = crowd.turkSubmitTo && safeUrl(crowd.turkSubmitTo);
  if (turk && crowd.assignment) {
    // Mechanical Turk ExternalQuestion: post the assignment back to the platform.
    const form = el("form", { method: "POST", action: new URL("/mturk/externalSubmit", turk).href });
    form.append(el("input", { type: "hidden", name: "assignmentId", value: crowd.assignment }),
                el("input", { type: "hidden", name: "completion_code", value: code }),
                el("button", { class: "primary", type: "submit", text: "Submit the HIT" }));
    ret.append(form);
  } else if (crowd.prolific) {
    const u = new URL("https://app.prolific.com/submissions/complete");
    u.searchParams.set("cc", code);
    ret.append(el("a", { href: u.href, text: "Return to Prolific" }));
  } else if (crowd.returnUrl && safeUrl(crowd.returnUrl)) {
    const u = safeUrl(crowd.returnUrl);
    u.searchParams.set("code", code);
    ret.append(el("a", { href: u.href, text: "Return to the task platform" }));
  }
}

async function submit(kind) {
  if (state.busy || !state.task) return;
  const text = $("#instruction").value;
  const body = { instruction: text, did_nothing: kind === "nothing", cant_tell: kind === "canttell" };
  if (kind === "text" && !text.trim()) {
    toast("Write what the robot did as a command, or choose 'The robot did nothing' / 'I can't tell'.", "error");
    $("#instruction").focus();
    return;
  }
  state.busy = true;
  setButtons(false);
  try {
    const r = await api(state.token, "POST", `/api/assignments/${state.task.assignment_id}/submit`, body);
    toast(kind === "nothing" ? "Saved: the robot did nothing" : kind === "canttell" ? "Saved: can't tell"
      : "Saved");
    showProgress(r.progress);
    $("#instruction").blur();
    state.task = null;
    await nextTask();
  } catch (e) {
    toast(e.message, "error");
    if (e.status === 409) { state.task = null; await nextTask().catch((e2) => toast(e2.message, "error")); }
  } finally {
    state.busy = false;
    setButtons(true);
  }
}

function setButtons(on) {
  for (const id of ["#b-submit", "#b-nothing", "#b-canttell"]) $(id).disabled = !on;
}

function updateCount() {
  $("#count").textContent = `${$("#instruction").value.length} / ${state.maxChars}`;
}

function onKey(e) {
  const typing = e.target === $("#instruction");
  if (typing) {
    if (e.key === "Enter" && !e.shiftKey) { e.preventDefault(); submit("text"); }
    else if (e.key === "Escape") { e.preventDefault(); $("#instruction").blur(); }
    return;
  }
  if (e.target instanceof HTMLInputElement && e.target.type === "password") return;
  if (e.ctrlKey && e.key === "Enter") { e.preventDefault(); submit("text"); return; }
  if (e.ctrlKey || e.metaKey || e.altKey || $("#work").classList.contains("hidden")) return;
  const k = e.key;
  const handled = {
    " ": () => player.toggle(), k: () => player.toggle(), K: () => player.toggle(),
    ArrowLeft: () => player.step(-1), ",": () => player.step(-1),
    ArrowRight: () => player.step(1), ".": () => player.step(1),
    Home: () => { player.pause(); player.seek(0); }, End: () => { player.pause(); player.seek(player.numFrames - 1); },
    "[": () => player.faster(-1), "]": () => player.faster(1), "-": () => player.faster(-1), "+": () => player.faster(1),
    l: () => { player.loop = !player.loop; showFrame(player.frame, player); },
    L: () => { player.loop = !player.loop; showFrame(player.frame, player); },
    t: () => $("#instruction").focus(), T: () => $("#instruction").focus(), "/": () => $("#instruction").focus(),
    n: () => submit("nothing"), N: () => submit("nothing"),
    c: () => submit("canttell"), C: () => submit("canttell"),
    Enter: () => submit("text"),
  }[k];
  if (handled) { e.preventDefault(); handled(); }
}

function wire() {
  $("#b-play").addEventListener("click", () => player.toggle());
  $("#b-back").addEventListener("click", () => player.step(-1));
  $("#b-fwd").addEventListener("click", () => player.step(1));
  $("#scrub").addEventListener("input", (e) => { player.pause(); player.seek(Number(e.target.value)); });
  $("#speed").addEventListener("change", (e) => player.setSpeed(Number(e.target.value)));
  $("#loop").addEventListener("change", (e) => { player.loop = e.target.checked; });
  $("#model-view").addEventListener("change", async (e) => {
    e.target.blur();  // keep Space for play / pause
    if (!player.lastArgs) return;
    const at = player.frame;
    await player.load(...player.lastArgs);
    player.seek(at);
  });
  $("#b-submit").addEventListener("click", () => submit("text"));
  $("#b-nothing").addEventListener("click", () => submit("nothing"));
  $("#b-canttell").addEventListener("click", () => submit("canttell"));
  $("#instruction").addEventListener("input", updateCount);
  document.addEventListener("keydown", onKey);
  $("#signin-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    setToken($("#signin-token").value.trim());
    await start();
  });
  // Buttons keep no focus after a click, so the keyboard shortcuts keep working.
  for (const b of document.querySelectorAll("#controls button, .label-form button")) {
    b.addEventListener("mouseup", () => b.blur());
  }
}

async function start() {
  try {
    if (await signIn()) await nextTask();
  } catch (e) {
    toast(e.message, "error");
  }
}

wire();
start();
