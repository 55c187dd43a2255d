// The 3-D replay (issue 17): two orders carried out on the same scene under the same noise
// (POST /api/replay once per side), drawn side by side with three.js (static/vendor) and played
// with one shared clock at the simulation's 30 frames per second. Objects are coloured by how
// far they moved from the settled start, lost ones red. window.mentalsimReplay exposes the
// state for the browser tests: stats.firstFrameMs / readyMs (from the click), stats.fps.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/OrbitControls.js";

const $ = (id) => document.getElementById(id);
const STRATEGIES = [
  ["planner", "planner (mental simulation)"],
  ["model", "model (champion)"],
  ["nearest_first", "nearest first"],
  ["highest_first", "highest first"],
  ["random", "random"],
  ["given", "given order…"],
];
const UNMOVED = new THREE.Color("#b0bec5");
const RAMP = [
  [0.0, UNMOVED],
  [0.02, new THREE.Color("#ffe082")],
  [0.05, new THREE.Color("#ffa726")],
  [0.1, new THREE.Color("#8e24aa")],
]; // metres moved -> colour, as the legend's gradient
const MIN_RATIO = 0.5; // the coarsest canvas resolution, canvas pixels per CSS pixel
const STILL = 0.002; // metres: less is the settling's jitter, drawn unmoved
const ACTIVE = new THREE.Color("#1f5f8b");
const LOST = new THREE.Color("#c62828");
const GRIPPER = new THREE.Color("#37474f");

const stats = {
  firstFrameMs: null, // from the click to the first frame drawn
  readyMs: null, // to both sides drawn
  answeredMs: {}, // side -> to its answer's arrival
  renders: 0, // during the last playback
  playSeconds: 0,
  fps: null,
  pixelRatio: 1, // the canvas resolution the last playback ended at
  plays: 0,
  busy: 0, // answers 429 (every replay slot taken) tried again, since the page was opened
};
const replay = { stats, views: {}, frame: 0, frames: 0, fps: 30, playing: false, show: null };
window.mentalsimReplay = replay;

// Writes to the page only what changed: in headless software rendering every change costs a
// repaint of the page, which the playback's frame rate pays for.
function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}

function displacementColour(metres) {
  if (metres < STILL) return UNMOVED;
  for (let i = 1; i < RAMP.length; i++) {
    const [x1, c1] = RAMP[i];
    if (metres <= x1) {
      const [x0, c0] = RAMP[i - 1];
      return new THREE.Color().lerpColors(c0, c1, (metres - x0) / (x1 - x0));
    }
  }
  return RAMP[RAMP.length - 1][1];
}

function shapeGeometry(object) {
  if (object.shape === "box") return new THREE.BoxGeometry(...object.size);
  if (object.shape === "cylinder") {
    const geometry = new THREE.CylinderGeometry(object.radius, object.radius, object.height, 24);
    return geometry.rotateX(Math.PI / 2); // three's cylinders stand along y, ours along z
  }
  const geometry = new THREE.BufferGeometry(); // a mesh: its convex hull, as simulated
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(object.vertices.flat(), 3));
  geometry.setIndex(object.faces.flat());
  geometry.computeVertexNormals();
  return geometry;
}

function withEdges(mesh, colour, opacity) {
  const lines = new THREE.LineSegments(
    new THREE.EdgesGeometry(mesh.geometry, 30), // outlines, not a cylinder's facets
    new THREE.LineBasicMaterial({ color: colour, transparent: true, opacity })
  );
  mesh.add(lines);
  return mesh;
}

// The frames of one side: the settled start, then every recorded frame of every step, then the
// step's result (the removed object gone). Objects not recorded in a step keep their pose.
function timeline(run, geometry) {
  const poses = { ...run.replay.start };
  const start = geometry.gripper.start;
  let gripper = [...start, 0, 0, 0, 1];
  const lost = [];
  const frames = [{ poses: { ...poses }, gripper, step: -1, active: null, lost: [] }];
  run.steps.forEach((step, s) => {
    const recorded = Object.entries(step.frames);
    const length = Math.max(0, ...recorded.map(([, list]) => list.length));
    for (let i = 0; i < length; i++) {
      for (const [id, list] of recorded) {
        const pose = list[Math.min(i, list.length - 1)];
        if (id === "gripper") gripper = pose;
        else poses[id] = pose;
      }
      frames.push({ poses: { ...poses }, gripper, step: s, active: step.object, lost: [...lost] });
    }
    if (step.outcome === "removed") poses[step.object] = null;
    lost.push(...step.lost);
    frames.push({ poses: { ...poses }, gripper, step: s, active: null, lost: [...lost] });
  });
  return frames;
}

// One WebGL canvas behind both views' drawing areas, each view drawn into its own rectangle:
// software WebGL pays for every canvas it composites and for every pixel, so one canvas, only as
// tall as the views, and fewer pixels when the playback falls below 30 fps (see play()).
class Stage {
  constructor(container) {
    this.container = container;
    this.ratio = 1; // canvas pixels per CSS pixel
    this.renderer = new THREE.WebGLRenderer({ antialias: false, alpha: true });
    this.renderer.setPixelRatio(this.ratio);
    this.renderer.setScissorTest(true);
    this.renderer.domElement.className = "replay-stage";
    container.prepend(this.renderer.domElement);
    new ResizeObserver(() => this.resize()).observe(container);
  }

  resize() {
    const holder = replay.views.left.holder;
    const { clientWidth: width } = this.container;
    if (!width || !holder.offsetHeight) return;
    this.renderer.domElement.style.top = `${holder.offsetTop}px`;
    this.renderer.setSize(width, holder.offsetHeight);
    this.measure();
    this.render();
  }

  setRatio(ratio) {
    if (ratio === this.ratio) return;
    this.ratio = ratio;
    this.renderer.setPixelRatio(ratio);
    this.resize();
  }

  coarser() {
    this.setRatio(Math.max(MIN_RATIO, this.ratio - 0.25));
  }

  // Each view's rectangle on the canvas, measured when the layout changes, not every frame:
  // measuring after the frame's text updates would force a layout per frame.
  measure() {
    const box = this.renderer.domElement.getBoundingClientRect();
    for (const view of Object.values(replay.views)) {
      const r = view.holder.getBoundingClientRect();
      view.rect = [r.left - box.left, box.bottom - r.bottom, r.width, r.height]; // rows from below
      view.resize();
    }
  }

  render() {
    for (const view of Object.values(replay.views)) {
      if (!view.scene || !view.rect) continue;
      this.renderer.setViewport(...view.rect);
      this.renderer.setScissor(...view.rect);
      this.renderer.render(view.scene, view.camera);
    }
  }
}

class View {
  constructor(figure) {
    this.figure = figure;
    this.holder = figure.querySelector(".replay-canvas");
    this.lostLabel = figure.querySelector(".replay-lost-label");
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.05, 60);
    this.camera.up.set(0, 0, 1); // z is up in the scene
    this.controls = new OrbitControls(this.camera, this.holder);
    this.controls.addEventListener("change", () => render());
    this.run = null;
    this.frames = [];
    this.scene = null;
  }

  resize() {
    const { clientWidth: width, clientHeight: height } = this.holder;
    if (!width || !height) return;
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
  }

  build(geometry, start) {
    this.scene?.traverse((part) => {
      part.geometry?.dispose(); // the previous scene's buffers: WebGL does not collect them
      part.material?.dispose();
    });
    const scene = new THREE.Scene();
    scene.background = new THREE.Color("#fafbfc");
    scene.add(new THREE.HemisphereLight("#ffffff", "#8a8f96", 2.2));
    const sun = new THREE.DirectionalLight("#ffffff", 1.4);
    sun.position.set(-2, -3, 5);
    scene.add(sun);
    // what the objects stand on is solid; walls, roof and boards above are outlines, so the
    // objects stay visible from any side (and software WebGL fills the view only once)
    const floor = new THREE.MeshLambertMaterial({ color: "#dfe4e8" });
    const edges = new THREE.LineBasicMaterial({ color: "#78909c" });
    for (const box of geometry.statics) {
      const shape = new THREE.BoxGeometry(...box.half_extents.map((h) => 2 * h));
      const outline = new THREE.LineSegments(new THREE.EdgesGeometry(shape), edges);
      const under = box.centre[2] + box.half_extents[2] <= geometry.workspace.lo[2] + 1e-6;
      const part = under ? new THREE.Mesh(shape, floor) : outline;
      if (under) part.add(outline);
      part.position.set(...box.centre);
      scene.add(part);
    }
    const { lo, hi } = geometry.workspace;
    const workspace = new THREE.LineSegments(
      new THREE.EdgesGeometry(new THREE.BoxGeometry(...hi.map((h, i) => h - lo[i]))),
      new THREE.LineDashedMaterial({ color: "#1f5f8b", dashSize: 0.05, gapSize: 0.04 })
    );
    workspace.computeLineDistances();
    workspace.position.set(...hi.map((h, i) => (h + lo[i]) / 2));
    scene.add(workspace);
    this.objects = {};
    for (const object of geometry.objects) {
      const material = new THREE.MeshLambertMaterial({ color: UNMOVED, flatShading: true });
      const mesh = withEdges(new THREE.Mesh(shapeGeometry(object), material), "#1d2733", 0.35);
      mesh.name = object.id;
      scene.add(mesh);
      this.objects[object.id] = mesh;
    }
    const box = new THREE.Mesh(
      new THREE.BoxGeometry(...geometry.gripper.size),
      new THREE.MeshLambertMaterial({ color: GRIPPER })
    );
    box.position.set(...geometry.gripper.centre); // the body's origin is the tool tip
    this.gripper = new THREE.Group();
    this.gripper.add(box);
    scene.add(this.gripper);
    this.scene = scene;
    this.start = start;
    this.aim(geometry, start);
  }

  aim(geometry, start) {
    const points = Object.values(start).map((p) => new THREE.Vector3(p[0], p[1], p[2]));
    points.push(new THREE.Vector3(...geometry.gripper.start));
    const bounds = new THREE.Box3().setFromPoints(points);
    const target = bounds.getCenter(new THREE.Vector3());
    const size = Math.max(bounds.getSize(new THREE.Vector3()).length(), 0.6);
    // from the robot's side (-x), a little to its right (-y) and above
    const away = new THREE.Vector3(-1.2, -1.0, 0.9).multiplyScalar(1.3 * size);
    this.camera.position.copy(target).add(away);
    this.controls.target.copy(target);
    this.controls.update();
  }

  show(run) {
    this.run = run;
    this.frames = run ? timeline(run, run.geometry) : [];
  }

  // A pose at fraction t of the way to the next recorded one (q: none, or not blended).
  place(object3d, p, q, t) {
    object3d.visible = p != null;
    if (!p) return;
    object3d.position.set(p[0], p[1], p[2]);
    object3d.quaternion.set(p[3], p[4], p[5], p[6]);
    if (q && t > 0) {
      object3d.position.lerp(new THREE.Vector3(q[0], q[1], q[2]), t);
      object3d.quaternion.slerp(new THREE.Quaternion(q[3], q[4], q[5], q[6]), t);
    }
  }

  setFrame(at) {
    if (!this.scene) return;
    if (!this.frames.length) {
      for (const [id, mesh] of Object.entries(this.objects)) this.place(mesh, this.start[id]);
      this.gripper.visible = false;
      return;
    }
    const last = this.frames.length - 1;
    const k = Math.min(Math.floor(at), last);
    const a = this.frames[k];
    const b = this.frames[Math.min(k + 1, last)];
    const t = k < last && b.step === a.step ? at - k : 0;
    for (const [id, mesh] of Object.entries(this.objects)) {
      this.place(mesh, a.poses[id], b.poses[id], t);
      if (!mesh.visible) continue;
      const s = this.start[id];
      const moved = mesh.position.distanceTo(new THREE.Vector3(s[0], s[1], s[2]));
      const colour = a.lost.includes(id)
        ? LOST
        : id === a.active
          ? ACTIVE
          : displacementColour(moved);
      mesh.material.color.copy(colour);
    }
    this.place(this.gripper, a.gripper, b.gripper, t);
    if (this.lostLabel.hidden !== !a.lost.length) this.lostLabel.hidden = !a.lost.length;
    setText(this.lostLabel, "lost: " + a.lost.join(", "));
    if (this.figure.dataset.lost !== a.lost.join(",")) this.figure.dataset.lost = a.lost.join(",");
    this.describe(a);
  }

  describe(frame) {
    const text = this.figure.querySelector(".replay-step");
    const steps = this.run ? this.run.steps : [];
    if (frame.step < 0) {
      setText(text, `start: ${steps.length} steps to come`);
      return;
    }
    const step = steps[frame.step];
    const cost = step.cost == null ? "no node cost" : `node cost ${step.cost.toFixed(3)}`;
    const lost = step.lost.length ? `, lost ${step.lost.join(", ")}` : "";
    const what = `${step.object} ${step.outcome}, ${cost}${lost}`;
    setText(text, `step ${frame.step + 1} of ${steps.length}: ${what}`);
  }

  colourOf(id) {
    return this.objects ? "#" + this.objects[id].material.color.getHexString() : null;
  }
}

function esc(text) {
  const div = document.createElement("div");
  div.textContent = text == null ? "" : String(text);
  return div.innerHTML;
}

function summary(run) {
  const lost = run.lost.length
    ? `<span class="lost">lost: ${esc(run.lost.join(", "))}</span>`
    : "lost: none";
  const failed = run.failures.length ? `; not removable: ${esc(run.failures.join(", "))}` : "";
  return (
    `damage <b>${run.damage.toFixed(3)}</b> (node costs ${run.cost.toFixed(3)} + 20 per lost ` +
    `object); ${lost}${failed}<br>order ${esc(run.order.join(" → "))}` +
    (run.sequence.join() === run.order.join()
      ? ""
      : `, carried out ${esc(run.sequence.join(" → "))}`)
  );
}

function setFrame(at) {
  replay.frame = at;
  for (const view of Object.values(replay.views)) view.setFrame(at);
  const k = Math.floor(at);
  if ($("replay-slider").value !== String(k)) $("replay-slider").value = String(k);
  setText(
    $("replay-frame"),
    `frame ${k} / ${Math.max(replay.frames - 1, 0)} · ${(k / replay.fps).toFixed(2)} s simulated`
  );
}

function render() {
  replay.stage.render();
}

function pause() {
  replay.playing = false;
  $("replay-play").innerHTML = "&#9654; play";
  replay.stage.setRatio(1); // a still view is drawn sharp
}

function play() {
  if (replay.frame >= replay.frames - 1) setFrame(0);
  replay.playing = true;
  $("replay-play").textContent = "❚❚ pause";
  const from = replay.frame;
  let began = null; // the first frame's time: rAF's clock may run behind performance.now()
  let renders = 0;
  let recent = null; // the last few renders' rate
  const tick = (now) => {
    if (!replay.playing) return;
    began ??= now;
    recent ??= { since: now, renders: 0 };
    const at = from + ((now - began) / 1000) * replay.fps;
    const end = at >= replay.frames - 1;
    setFrame(end ? replay.frames - 1 : at);
    render();
    renders += 1;
    recent.renders += 1;
    if (recent.renders === 10) {
      // below 30 fps: fewer pixels, as a game lowers its resolution
      if ((10 * 1000) / (now - recent.since) < 30) replay.stage.coarser();
      recent = { since: now, renders: 0 };
    }
    if (!end) {
      requestAnimationFrame(tick);
      return;
    }
    const seconds = (now - began) / 1000;
    Object.assign(stats, { renders, playSeconds: seconds, fps: renders / seconds });
    stats.pixelRatio = replay.stage.ratio;
    stats.plays += 1;
    pause();
  };
  requestAnimationFrame(tick);
}

function stepBy(frames) {
  pause();
  setFrame(Math.max(0, Math.min(replay.frames - 1, Math.floor(replay.frame) + frames)));
  render();
}

function orderOf(side) {
  const value = $(`replay-${side}-order`).value;
  if (value !== "given") return value;
  return $(`replay-${side}-given`)
    .value.split(",")
    .map((id) => id.trim())
    .filter(Boolean);
}

function sceneOf() {
  if ($("replay-source").value === "stored") {
    const campaign = window.mentalsimDashboard && window.mentalsimDashboard.campaign;
    const index = $("replay-scene").value;
    if (!campaign || index === "") throw new Error("no stored scene: pick a campaign with scenes");
    return { campaign, scene_index: Number(index) };
  }
  try {
    return { scene: JSON.parse($("replay-json").value) };
  } catch (error) {
    throw new Error(`the pasted scene is not JSON: ${error.message}`);
  }
}

const BUSY_TRIES = 30; // a 429 (every replay slot taken) is tried again after its Retry-After

async function fetchSide(body, waiting) {
  for (let tried = 1; ; tried += 1) {
    const response = await fetch("/api/replay", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    const answer = await response.json().catch(() => ({ detail: response.statusText }));
    if (response.ok) return answer;
    if (response.status !== 429 || tried === BUSY_TRIES) {
      throw new Error(answer.detail || response.statusText);
    }
    stats.busy += 1;
    const seconds = Math.max(1, Number(response.headers.get("Retry-After")) || 1);
    waiting(`every simulation slot is busy: trying again in ${seconds} s (${tried} of ${BUSY_TRIES - 1})…`);
    await new Promise((resolve) => setTimeout(resolve, 1000 * seconds));
  }
}

async function load(event) {
  event.preventDefault();
  pause();
  const began = performance.now();
  Object.assign(stats, { firstFrameMs: null, readyMs: null, fps: null, answeredMs: {} });
  let where;
  try {
    where = sceneOf();
  } catch (error) {
    $("replay-status").textContent = error.message;
    return;
  }
  const seed = Number($("replay-seed").value) || 0;
  $("replay-status").textContent = "simulating…";
  for (const button of ["replay-play", "replay-back", "replay-forward", "replay-slider"]) {
    $(button).disabled = true;
  }
  let built = false;
  const sides = ["left", "right"].map(async (side) => {
    const view = replay.views[side];
    const order = orderOf(side);
    view.figure.querySelector(".replay-title").textContent =
      typeof order === "string" ? STRATEGIES.find(([v]) => v === order)[1] : "given order";
    view.figure.querySelector(".replay-summary").textContent =
      order === "planner" ? "planning (at most 1.5 s)…" : "simulating…";
    view.show(null);
    try {
      const caption = view.figure.querySelector(".replay-summary");
      const run = await fetchSide({ ...where, order, seed }, (text) => {
        caption.textContent = text;
      });
      stats.answeredMs[side] = performance.now() - began;
      replay.fps = run.replay.fps; // frames per simulated second
      if (!built) {
        built = true; // both sides share the scene and its settled start (the same seed)
        for (const each of Object.values(replay.views)) each.build(run.geometry, run.replay.start);
      }
      view.show(run);
      view.figure.querySelector(".replay-summary").innerHTML = summary(run);
      replay.stage.resize(); // the titles and summaries may have moved the views
      return run;
    } catch (error) {
      view.figure.querySelector(".replay-summary").innerHTML =
        `<span class="error">${esc(error.message)}</span>`;
      return null;
    } finally {
      replay.frames = Math.max(1, ...Object.values(replay.views).map((v) => v.frames.length));
      $("replay-slider").max = String(replay.frames - 1);
      setFrame(0);
      render();
      if (stats.firstFrameMs == null && built) stats.firstFrameMs = performance.now() - began;
    }
  });
  const runs = await Promise.all(sides);
  stats.readyMs = performance.now() - began;
  const ok = runs.filter(Boolean).length;
  $("replay-status").textContent = ok
    ? `ready in ${(stats.readyMs / 1000).toFixed(2)} s, seed ${seed}`
    : "nothing to replay";
  for (const button of ["replay-play", "replay-back", "replay-forward", "replay-slider"]) {
    $(button).disabled = !ok;
  }
}

let scenesOf = null;
let addressUsed = false; // the address's ?scene= picked the first stored scene

async function fillScenes() {
  const campaign = window.mentalsimDashboard && window.mentalsimDashboard.campaign;
  if (!campaign || campaign === scenesOf) return;
  scenesOf = campaign;
  const response = await fetch(`/api/campaigns/${encodeURIComponent(campaign)}/scenes`);
  const scenes = response.ok ? await response.json() : [];
  $("replay-scene").innerHTML = scenes
    .map((s) => `<option value="${s.scene}">${s.scene} (${esc(s.split)})</option>`)
    .join("");
  // a scene named in the address (a failed job's link in the history panel), on first fill
  const wanted = new URLSearchParams(location.search).get("scene");
  if (!addressUsed && wanted !== null && scenes.some((s) => String(s.scene) === wanted)) {
    $("replay-scene").value = wanted;
  }
  addressUsed = true;
}

function sourceChanged() {
  const stored = $("replay-source").value === "stored";
  $("replay-stored").hidden = !stored;
  $("replay-posted").hidden = stored;
}

function setUp() {
  for (const side of ["left", "right"]) {
    const select = $(`replay-${side}-order`);
    select.innerHTML = STRATEGIES.map(([v, text]) => `<option value="${v}">${text}</option>`)
      .join("");
    select.value = side === "left" ? "planner" : "model";
    select.addEventListener("change", () => {
      $(`replay-${side}-given`).hidden = select.value !== "given";
    });
    replay.views[side] = new View($(`replay-${side}`));
  }
  replay.stage = new Stage(document.querySelector(".replay-views"));
  replay.show = (frame) => stepBy(frame - Math.floor(replay.frame)); // paused at a frame
  $("replay-source").addEventListener("change", sourceChanged);
  $("replay-file").addEventListener("change", async (event) => {
    const [file] = event.target.files;
    if (file) $("replay-json").value = await file.text();
  });
  $("replay-form").addEventListener("submit", load);
  $("replay-play").addEventListener("click", () => (replay.playing ? pause() : play()));
  $("replay-back").addEventListener("click", () => stepBy(-1));
  $("replay-forward").addEventListener("click", () => stepBy(1));
  $("replay-slider").addEventListener("input", (event) => {
    pause();
    setFrame(Number(event.target.value));
    render();
  });
  sourceChanged();
  setInterval(() => fillScenes().catch(() => (scenesOf = null)), 1000);
}

setUp();
