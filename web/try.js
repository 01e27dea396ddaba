// The try page: a demo scene (or an uploaded image), an instruction, and the answer drawn. The plan comes from
// POST /api/plan as any client gets it; executing it is the demo's simulator (app/routes/demo.py).
import { $, ApiError, api, clearToken, el, setToken, takeTokenFromUrl, toast } from "./common.js";

const TOKEN_KEY = "lorel.try.token";
const state = { token: null, scene: null, upload: null, busy: false };

function setStatus(text, kind = "") {
  const s = $("#status");
  s.textContent = text;
  s.className = `small ${kind}`;
}

function showImages(container, b64s) {
  container.replaceChildren(...b64s.map((b, i) =>
    el("img", { src: `data:image/png;base64,${b}`, alt: `camera ${i + 1}` })));
}

function signedOut(message) {
  clearToken(TOKEN_KEY);
  state.token = null;
  $("#app").classList.add("hidden");
  $("#signin").classList.remove("hidden");
  if (message) toast(message, "error");
}

async function call(method, path, body) {
  try {
    return await api(state.token, method, path, body, { retries: 0 });
  } catch (e) {
    if (e instanceof ApiError && (e.status === 401 || e.status === 403)) signedOut(e.message);
    throw e;
  }
}

async function loadScene() {
  const seed = Number($("#seed").value || 0);
  const task = $("#task").value;
  const q = new URLSearchParams({ seed: String(seed) });
  if (task) q.set("task", task);
  const scene = await call("GET", `/api/demo/scene?${q}`);
  state.scene = scene;
  state.upload = null;
  $("#upload").value = "";
  showImages($("#scene-views"), scene.images);
  $("#scene-caption").textContent = `simulated tabletop, seed ${scene.seed}, ` +
    (scene.task ? `start of task "${scene.tasks[scene.task]}"` : "random layout") +
    ` · ${scene.cameras.join(", ")} at ${scene.image_size}px`;
  document.body.dataset.scene = `${scene.seed}:${scene.task || ""}`;
  return scene;
}

function fillChoices(scene) {
  const sel = $("#task");
  for (const [name, instruction] of Object.entries(scene.tasks)) {
    sel.append(el("option", { value: name, text: instruction }));
  }
  const list = $("#example-list");
  const box = $("#examples");
  for (const ex of scene.examples) {
    list.append(el("option", { value: ex }));
    box.append(el("button", { type: "button", text: ex, onclick: () => { $("#instruction").value = ex; } }));
  }
}

async function uploadImage(file) {
  // The models take images of their own size: the upload is drawn (centre crop, scaled) onto one.
  const size = state.scene.image_size;
  if (state.scene.cameras.length !== 1) {
    throw new Error(`the models use ${state.scene.cameras.length} cameras; an upload gives one image`);
  }
  const bmp = await createImageBitmap(file);
  const side = Math.min(bmp.width, bmp.height);
  const canvas = el("canvas", { width: size, height: size });
  canvas.getContext("2d").drawImage(bmp, (bmp.width - side) / 2, (bmp.height - side) / 2, side, side, 0, 0, size, size);
  state.upload = canvas.toDataURL("image/png").split(",")[1];
  showImages($("#scene-views"), [state.upload]);
  $("#scene-caption").textContent = `uploaded image ${file.name}, scaled to ${size}px: planned from, but the ` +
    "simulator cannot execute a plan from a photo (it has no state for it)";
  document.body.dataset.scene = "upload";
}

function options() {
  const o = { seed: 0 };
  for (const k of ["samples", "iterations"]) {
    const v = $(`#${k}`).value;
    if (v) o[k] = Number(v);
  }
  return o;
}

async function showVideo(url) {
  const res = await fetch(url, { headers: { Authorization: `Bearer ${state.token}` } });
  if (!res.ok) throw new ApiError(res.status, `could not load the rollout video (${res.status})`);
  const v = $("#rollout");
  if (v.src) URL.revokeObjectURL(v.src);
  v.src = URL.createObjectURL(await res.blob());
  v.play().catch(() => {});  // autoplay may be refused; the controls are there
}

async function plan(instruction) {
  const scene = state.scene;
  const fromUpload = state.upload !== null;
  document.body.dataset.state = "planning";
  setStatus("planning (the CEM search runs in the service's planner process)...");
  $("#plan-btn").disabled = true;
  try {
    const out = await call("POST", "/api/plan", {
      instruction, images: fromUpload ? [state.upload] : scene.images, options: options() });
    $("#result").classList.remove("hidden");
    showImages($("#predicted"), out.predicted_final_images);
    $("#r-instruction").textContent = instruction;
    $("#r-reward").textContent = `${out.predicted_reward.toFixed(3)} (R(s0, predicted final frame, instruction))`;
    $("#r-time").textContent = `${out.timing.plan_s.toFixed(2)} s planning, ${out.timing.total_s.toFixed(2)} s ` +
      `in all (${out.options.samples} samples × ${out.options.horizon} steps × ${out.options.iterations} iterations)`;
    $("#r-models").textContent = Object.entries(out.models).map(([k, v]) => `${k} ${v}`).join(" · ");
    for (const id of ["#r-label", "#r-task"]) $(id).textContent = "";
    $("#reached").replaceChildren();
    $("#rollout").removeAttribute("src");
    $("#reached-fig").classList.toggle("hidden", fromUpload);
    $("#video-fig").classList.toggle("hidden", fromUpload);
    document.body.dataset.state = "planned";
    if (fromUpload) {
      $("#r-label").textContent = "not executed: an uploaded image has no simulator state";
      setStatus("planned from the uploaded image", "ok");
      return;
    }
    setStatus("planned; executing the plan in the simulator...");
    const ex = await call("POST", "/api/demo/execute",
      { seed: scene.seed, task: scene.task, actions: out.actions, instruction });
    showImages($("#reached"), ex.final_images);
    $("#r-label").textContent = `"${ex.simulator_label}" (the simulator's procedural label of the change)`;
    const t = ex.outcomes.find((o) => o.task === ex.instruction_task);
    const task = $("#r-task");
    if (t) {
      task.textContent = `${t.instruction}: ${t.success ? "success" : "not reached"} (moved ${t.progress.toFixed(3)})`;
      task.className = t.success ? "ok" : "bad";
    } else {
      const done = ex.outcomes.filter((o) => o.success).map((o) => o.instruction);
      task.textContent = `the instruction is not one of the six tasks; tasks the rollout completed: ` +
        (done.length ? done.join(", ") : "none");
      task.className = "";
    }
    await showVideo(ex.video);
    document.body.dataset.state = "executed";
    setStatus(`done: plan ${out.timing.total_s.toFixed(2)} s, simulation ${ex.sim_s.toFixed(2)} s`, "ok");
  } catch (e) {
    document.body.dataset.state = "error";
    setStatus(e.message, "bad");
  } finally {
    $("#plan-btn").disabled = false;
  }
}

async function start() {
  $("#signin").classList.add("hidden");
  try {
    const scene = await loadScene();
    fillChoices(scene);
    $("#app").classList.remove("hidden");
    document.body.dataset.ready = "1";
  } catch (e) {
    if (!(e instanceof ApiError && (e.status === 401 || e.status === 403))) toast(e.message, "error");
  }
}

function init() {
  state.token = takeTokenFromUrl(TOKEN_KEY);
  $("#signin-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    setToken($("#signin-token").value.trim(), TOKEN_KEY);
    state.token = $("#signin-token").value.trim();
    start();
  });
  $("#scene-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    loadScene().catch((e) => setStatus(e.message, "bad"));
  });
  $("#upload").addEventListener("change", (ev) => {
    const f = ev.target.files[0];
    if (f) uploadImage(f).catch((e) => setStatus(e.message, "bad"));
  });
  $("#plan-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const text = $("#instruction").value.trim();
    if (text) plan(text);
  });
  if (state.token) start(); else $("#signin").classList.remove("hidden");
}

init();
