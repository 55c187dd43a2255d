// The mentalsim dashboard: polls the JSON under /api and draws five panels. Plain JS, no build
// step; Chart.js (static/vendor) draws the learning curve and the histogram, our own SVG the
// heat map and the scene. window.mentalsimDashboard exposes the state for the browser tests.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";
  const ACCENT = "#1f5f8b";
  const GOOD = "#2e7d32";
  const BAD = "#c62828";
  const PRUNE = [
    ["known_subtree", "known subtree"],
    ["cost_exceeded", "cost exceeded"],
    ["active_moved", "active object moved"],
    ["out_of_workspace", "out of workspace"],
    ["planning_failure", "planning failure"],
  ];
  const WORKER_STATES = {
    working: "working",
    paused_load: "paused for load",
    outside_window: "outside the time window",
    starting: "starting",
    stopped: "stopped",
    lost: "lost (no heartbeat)",
  };
  const HISTOGRAM_ROWS = 10;

  const state = {
    campaign: new URLSearchParams(location.search).get("campaign"),
    scene: null,
    refresh: 3,
    charts: {},
    slowKey: null,
    slowAt: 0,
    dirty: true,
    polls: 0,
  };
  window.mentalsimDashboard = state;

  function esc(text) {
    const div = document.createElement("div");
    div.textContent = text == null ? "" : String(text);
    return div.innerHTML;
  }

  function fixed(value, digits = 3) {
    if (value == null) return "–";
    const number = Number(value);
    return (Math.abs(number) < 0.5 * 10 ** -digits ? 0 : number).toFixed(digits); // no "-0.000"
  }

  function percent(value) {
    return value == null ? "–" : (100 * value).toFixed(1) + " %";
  }

  async function getJSON(url) {
    const response = await fetch(url, { cache: "no-store" });
    const body = await response.json().catch(() => ({ detail: response.statusText }));
    if (!response.ok) {
      const error = new Error(body.detail || response.statusText);
      error.status = response.status;
      throw error;
    }
    return body;
  }

  function api(path) {
    return "/api/campaigns/" + encodeURIComponent(state.campaign) + path;
  }

  function showEmpty(id, text, isError = false) {
    const node = $(id);
    node.hidden = !text;
    node.textContent = text || "";
    node.classList.toggle("error", Boolean(isError));
  }

  // ---- campaign selector ------------------------------------------------------------------

  function fillCampaigns(campaigns) {
    const select = $("campaign");
    const names = campaigns.map((c) => c.name);
    if (state.campaign == null && names.length) state.campaign = names[0];
    const options = campaigns.map(
      (c) => [c.name, `${c.name} (${c.scenario}${c.trained ? ", trained" : ""})`]
    );
    if (state.campaign != null && !names.includes(state.campaign)) {
      options.push([state.campaign, `${state.campaign} (unknown)`]);
    }
    if (!options.length) options.push(["", "no campaign yet"]);
    const key = JSON.stringify(options);
    if (select.dataset.key !== key) {
      select.innerHTML = options
        .map(([value, text]) => `<option value="${esc(value)}">${esc(text)}</option>`)
        .join("");
      select.dataset.key = key;
    }
    select.value = state.campaign == null ? "" : state.campaign;
    select.disabled = !campaigns.length;
  }

  $("campaign").addEventListener("change", (event) => {
    state.campaign = event.target.value;
    state.scene = null;
    state.dirty = true;
    history.replaceState(null, "", "?campaign=" + encodeURIComponent(state.campaign));
    refreshCampaign().catch(reportError);
  });

  $("scene").addEventListener("change", (event) => {
    state.scene = Number(event.target.value);
    refreshPatterns().catch(reportError);
  });

  // ---- learning curve (Fig. 14) -----------------------------------------------------------

  function curveChart() {
    if (state.charts.curve) return state.charts.curve;
    const point = (radius, style, color) => ({
      showLine: false,
      clip: 12, // markers at the ends of the axis are drawn whole
      pointRadius: radius,
      pointHoverRadius: radius + 2,
      pointStyle: style,
      pointBorderColor: color,
      pointBackgroundColor: "rgba(0,0,0,0)",
      pointBorderWidth: 2,
      borderColor: color,
      backgroundColor: color,
    });
    state.charts.curve = new Chart($("curve-chart"), {
      type: "line",
      data: {
        datasets: [
          { label: "Q1", data: [], pointRadius: 0, borderWidth: 0, fill: false },
          {
            label: "Q1–Q3 over the test scenes",
            data: [],
            pointRadius: 0,
            borderWidth: 0,
            fill: "-1",
            backgroundColor: "rgba(31,95,139,0.18)",
          },
          {
            label: "median τ_w",
            data: [],
            borderColor: ACCENT,
            backgroundColor: ACCENT,
            pointRadius: 3,
            borderWidth: 2,
          },
          { label: "promoted", data: [], ...point(7, "circle", GOOD) },
          { label: "rejected", data: [], ...point(8, "crossRot", BAD) },
          {
            label: "least-squares fit",
            data: [],
            borderColor: "#888",
            borderDash: [6, 4],
            borderWidth: 1.5,
            pointRadius: 0,
          },
        ],
      },
      options: {
        animation: false,
        maintainAspectRatio: false,
        parsing: false,
        layout: { padding: { right: 12 } },
        spanGaps: true,
        scales: {
          x: { type: "linear", title: { display: true, text: "training scenes" } },
          y: { title: { display: true, text: "τ_w on the test scenes" }, suggestedMax: 1 },
        },
        plugins: {
          legend: { labels: { filter: (item) => item.text !== "Q1" } },
          tooltip: {
            callbacks: {
              label: (ctx) => `${ctx.dataset.label}: ${fixed(ctx.parsed.y)}`,
            },
          },
        },
      },
    });
    return state.charts.curve;
  }

  function drawCurve(curve) {
    const points = curve.evaluations;
    const batches = curve.state ? curve.state.total_batches : null;
    const training = curve.trainings_not_finished.length
      ? `; training batch ${curve.trainings_not_finished.join(", ")} now`
      : "";
    const slope = curve.fit ? `; best fit slope ${fixed(curve.fit.slope * 10)} per 10 scenes` : "";
    const shipped = curve.against_shipped;
    const versus = !shipped
      ? ""
      : shipped.beaten
        ? `; beat the shipped champion v${shipped.version} at batch ${shipped.beaten.batch}`
        : `; the shipped champion v${shipped.version} not beaten yet (it is replaced on ` +
          `≥ ${shipped.min_test_scenes} test scenes only, ${shipped.test_scenes} here)`;
    $("curve-caption").textContent =
      `${curve.campaign}: ${curve.scenario}, objects ${curve.object_set.join(", ")}; ` +
      `${points.length}${batches ? " of " + batches : ""} batches evaluated` +
      `${training}${slope}${versus}`;
    const at = (key) => points.map((e) => ({ x: e.training_scenes, y: e[key] }));
    const chart = curveChart();
    const [q1, q3, median, promoted, rejected, fit] = chart.data.datasets;
    q1.data = at("tau_w_q1");
    q3.data = at("tau_w_q3");
    median.data = at("tau_w_median");
    promoted.data = median.data.filter((_, i) => points[i].promoted);
    rejected.data = median.data.filter((_, i) => !points[i].promoted);
    fit.data = curve.fit
      ? [
          { x: curve.fit.x0, y: curve.fit.y0 },
          { x: curve.fit.x1, y: curve.fit.y1 },
        ]
      : [];
    chart.update("none");
    $("curve-chart").dataset.points = String(points.length);
    if (!points.length) {
      showEmpty(
        "curve-empty",
        curve.state
          ? "No batch evaluated yet: the first point appears when the trainer has evaluated batch 0."
          : "This campaign is not a trained campaign: it has no learning curve."
      );
    } else {
      showEmpty("curve-empty", "");
    }
  }

  // ---- preference patterns (Figs. 11-12) ---------------------------------------------------

  function svg(tag, attrs, text) {
    const node = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (text != null) node.textContent = text;
    return node;
  }

  function blend(w) {
    // white (w = 0) to the accent colour (w = 1)
    const t = Math.max(0, Math.min(1, w));
    const c = [31, 95, 139].map((v) => Math.round(255 + (v - 255) * t));
    return `rgb(${c.join(",")})`;
  }

  function drawHeatmap(pattern) {
    const n = pattern.labels.length;
    const cell = 34;
    const left = 120;
    const top = 90;
    const root = svg("svg", {
      width: left + n * cell + 90,
      height: top + n * cell + 4,
      id: "heatmap-svg",
      role: "img",
      "data-scene": pattern.scene,
    });
    pattern.labels.forEach((label, i) => {
      const name = `${label}`;
      root.appendChild(
        svg("text", { x: left - 6, y: top + i * cell + cell / 2 + 4, "text-anchor": "end" }, name)
      );
      const x = left + i * cell + cell / 2;
      root.appendChild(
        svg("text", { x: x, y: top - 6, transform: `rotate(-40 ${x} ${top - 6})` }, name)
      );
    });
    pattern.weights.forEach((row, i) =>
      row.forEach((w, j) => {
        const rect = svg("rect", {
          x: left + j * cell,
          y: top + i * cell,
          width: cell - 1,
          height: cell - 1,
          fill: i === j ? "#eee" : blend(w),
          class: "cell",
        });
        rect.appendChild(
          svg("title", {}, `w(${pattern.labels[i]} before ${pattern.labels[j]}) = ${fixed(w, 2)}`)
        );
        root.appendChild(rect);
        if (i !== j) {
          root.appendChild(
            svg(
              "text",
              {
                x: left + j * cell + cell / 2,
                y: top + i * cell + cell / 2 + 4,
                "text-anchor": "middle",
                fill: w > 0.55 ? "#fff" : "#1d2733",
              },
              fixed(w, 2)
            )
          );
        }
      })
    );
    $("heatmap").replaceChildren(root);
  }

  function drawHistogram(pattern) {
    const rows = pattern.histogram.slice(0, HISTOGRAM_ROWS);
    const labels = rows.map((_, i) => "#" + (i + 1));
    const data = rows.map((h) => h.count);
    if (!state.charts.histogram) {
      state.charts.histogram = new Chart($("histogram-chart"), {
        type: "bar",
        data: {
          labels: [],
          datasets: [
            { label: "repetitions", data: [], backgroundColor: ACCENT, maxBarThickness: 48 },
          ],
        },
        options: {
          animation: false,
          maintainAspectRatio: false,
          plugins: {
            legend: { display: false },
            tooltip: {
              callbacks: {
                title: (items) => rows[items[0].dataIndex].sequence.join(" → "),
              },
            },
          },
          scales: { y: { beginAtZero: true, ticks: { precision: 0 } } },
        },
      });
    }
    const chart = state.charts.histogram;
    chart.options.plugins.tooltip.callbacks.title = (items) =>
      rows[items[0].dataIndex].sequence.join(" → ");
    chart.data.labels = labels;
    chart.data.datasets[0].data = data;
    chart.update("none");
    $("histogram-chart").dataset.bars = String(rows.length);
    const more = pattern.histogram.length - rows.length;
    $("histogram-table").innerHTML =
      '<tr><th>#</th><th class="text">sequence (first removed first)</th><th>count</th><th>τ</th><th>τ_w</th></tr>' +
      rows
        .map(
          (h, i) =>
            `<tr><td>${i + 1}</td><td class="text">${esc(h.sequence.join(" → "))}</td>` +
            `<td>${h.count}</td><td>${fixed(h.tau, 2)}</td><td>${fixed(h.tau_w, 2)}</td></tr>`
        )
        .join("") +
      (more > 0 ? `<tr><td colspan="5" class="text muted">${more} more sequences</td></tr>` : "");
  }

  function colour(type) {
    let h = 0;
    for (const ch of type) h = (h * 31 + ch.charCodeAt(0)) % 360;
    return `hsl(${h}, 45%, 72%)`;
  }

  function drawView(pattern, view, title, order, width, height) {
    // horizontal: -y (the robot looks along +x, +y is on its left); vertical: x (top) or z
    const ids = Object.keys(pattern.views);
    const flat = (id) =>
      pattern.views[id][view].map((p) => (view === "top" ? [-p[1], p[0]] : [-p[0], p[1]]));
    const all = ids.flatMap(flat);
    const xs = all.map((p) => p[0]);
    const ys = all.map((p) => p[1]);
    const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const pad = 14;
    const scale = Math.min((width - 2 * pad) / (x1 - x0 || 1), (height - 2 * pad - 14) / (y1 - y0 || 1));
    const sx = (x) => pad + (x - x0) * scale;
    const sy = (y) => height - pad - (y - y0) * scale;
    const root = svg("svg", { width, height, class: `scene-${view}`, role: "img" });
    root.appendChild(svg("text", { x: 4, y: 12, fill: "#66717d" }, title));
    // far objects first, so nearer ones cover them in the front view
    const depth = (id) => {
      const top = pattern.views[id].top;
      return top.reduce((s, p) => s + p[0], 0) / top.length;
    };
    const sorted = view === "front" ? [...ids].sort((a, b) => depth(b) - depth(a)) : ids;
    for (const id of sorted) {
      const points = flat(id);
      const poly = svg("polygon", {
        points: points.map((p) => `${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join(" "),
        fill: colour(pattern.views[id].type),
        stroke: "#1d2733",
        "stroke-width": 1,
        "fill-opacity": 0.85,
        "data-object": id,
      });
      poly.appendChild(svg("title", {}, `${id} (${pattern.views[id].type})`));
      root.appendChild(poly);
    }
    for (const id of sorted) {
      const points = flat(id);
      const cx = points.reduce((s, p) => s + p[0], 0) / points.length;
      const cy = points.reduce((s, p) => s + p[1], 0) / points.length;
      const rank = order.indexOf(id);
      if (rank < 0) continue;
      const g = svg("g", { class: "order", "data-object": id });
      g.appendChild(svg("circle", { cx: sx(cx), cy: sy(cy), r: 9, fill: "#fff", stroke: "#1d2733" }));
      g.appendChild(
        svg(
          "text",
          { x: sx(cx), y: sy(cy) + 4, "text-anchor": "middle", "font-weight": "bold" },
          String(rank + 1)
        )
      );
      root.appendChild(g);
    }
    return root;
  }

  function drawScene(pattern) {
    const order = pattern.histogram.length ? pattern.histogram[0].sequence : [];
    const top = drawView(pattern, "top", "top view (far side up)", order, 260, 190);
    const front = drawView(pattern, "front", "front view (robot's view)", order, 260, 170);
    const legend = document.createElement("ol");
    legend.id = "order-legend";
    legend.innerHTML = order
      .map(
        (id) =>
          `<li><span class="swatch" style="background:${colour(pattern.views[id].type)}"></span>` +
          `${esc(id)} <span class="muted">(${esc(pattern.views[id].type)})</span></li>`
      )
      .join("");
    $("scene-views").replaceChildren(top, front, legend);
  }

  function fillScenes(scenes) {
    const select = $("scene");
    const planned = scenes.filter((s) => s.samples > 0);
    if (state.scene == null || !scenes.some((s) => s.scene === state.scene)) {
      state.scene = planned.length ? planned[0].scene : scenes.length ? scenes[0].scene : null;
    }
    const options = scenes.map(
      (s) => [s.scene, `${s.scene} (${s.split}, batch ${s.batch}, ${s.samples} plans)`]
    );
    const key = JSON.stringify(options);
    if (select.dataset.key !== key) {
      select.innerHTML = options
        .map(([value, text]) => `<option value="${value}">${esc(text)}</option>`)
        .join("");
      select.dataset.key = key;
    }
    if (state.scene != null) select.value = String(state.scene);
    select.disabled = !scenes.length;
  }

  async function refreshPatterns() {
    if (state.scene == null) {
      $("preferences").hidden = true;
      showEmpty("preferences-empty", "No scene yet.");
      return;
    }
    const pattern = await getJSON(api(`/scenes/${state.scene}/patterns`));
    if (!pattern.weights) {
      $("preferences").hidden = true;
      showEmpty(
        "preferences-empty",
        `Scene ${pattern.scene} has no complete plan yet: its pattern appears once planned.`
      );
      return;
    }
    showEmpty("preferences-empty", "");
    $("preferences").hidden = false;
    drawHeatmap(pattern);
    drawHistogram(pattern);
    drawScene(pattern);
  }

  // ---- Table 2 ---------------------------------------------------------------------------

  function drawTable2(table) {
    if (!table.scenes.length) {
      $("table2").innerHTML = '<p class="empty">No plan stored yet for this campaign.</p>';
      return;
    }
    const columns = [
      ...table.scenes.map((s) => [`scene ${s.scene}`, s]),
      ["total", table.total],
      ["paper total", table.paper_total],
    ];
    const cost = (c) => (c.mean == null ? "–" : `${fixed(c.mean)} ± ${fixed(c.std)}`);
    const rows = [
      ["repetitions", (c) => (c.repetitions == null ? "" : c.repetitions)],
      ["cost per node, first-ranked sequence", (c) => cost(c.first_cost_per_node)],
      ["cost per node, second-ranked sequence", (c) => cost(c.second_cost_per_node)],
      ["pruned nodes, total", (c) => percent(c.pruned.total)],
      ...PRUNE.map(([key, text]) => [`&nbsp;&nbsp;${text}`, (c) => percent(c.pruned[key])]),
      ["nodes with significant movement", (c) => percent(c.significant)],
    ];
    const head = "<tr><th></th>" + columns.map(([name]) => `<th>${esc(name)}</th>`).join("") + "</tr>";
    const body = rows
      .map(([name, cell]) => `<tr><td>${name}</td>` + columns.map(([, c]) => `<td>${esc(cell(c))}</td>`).join("") + "</tr>")
      .join("");
    $("table2").innerHTML = `<div style="overflow-x:auto"><table id="table2-table">${head}${body}</table></div>`;
  }

  // ---- factory ---------------------------------------------------------------------------

  function drawFactory(f) {
    const jobs = f.jobs;
    const total = Object.values(jobs).reduce((a, b) => a + b, 0);
    const colours = { done: GOOD, running: ACCENT, queued: "#9aa7b3", failed: BAD };
    const bar = Object.entries(jobs)
      .filter(([, n]) => n > 0)
      .map(
        ([k, n]) =>
          `<span title="${k} ${n}" style="width:${(100 * n) / total}%;background:${colours[k]}"></span>`
      )
      .join("");
    const number = (label, value, id) =>
      `<div class="number"><b id="${id}">${esc(value)}</b>${esc(label)}</div>`;
    const depth = f.queue_depth == null ? "broker down" : f.queue_depth;
    const workers = f.workers.length
      ? "<div class=\"scroll\"><table id=\"workers-table\"><tr><th>worker</th><th>state</th><th>heartbeat</th>" +
        "<th>host CPU</th><th>others</th></tr>" +
        f.workers
          .map((w) => {
            const cpu = w.host_cpu == null ? 0 : Math.min(100, w.host_cpu);
            const silent = w.state !== "stopped" && w.heartbeat_age > 60 ? " (silent)" : "";
            return (
              `<tr><td class="text">${esc(w.name)}</td>` +
              `<td class="text state-${esc(w.state)}">${esc(WORKER_STATES[w.state] || w.state)}${silent}</td>` +
              `<td>${w.heartbeat_age.toFixed(0)} s ago</td>` +
              `<td><span class="cpu"><span style="width:${cpu}%"></span></span> ${fixed(w.host_cpu, 0)} %</td>` +
              `<td>${fixed(w.other_cpu, 0)} %</td></tr>`
            );
          })
          .join("") +
        "</table></div>"
      : '<p class="empty">No worker has reported yet: start one with <code>mentalsim worker</code>.</p>';
    $("factory").innerHTML =
      '<div class="numbers">' +
      number("queued", jobs.queued, "jobs-queued") +
      number("running", jobs.running, "jobs-running") +
      number("done", jobs.done, "jobs-done") +
      number("failed", jobs.failed, "jobs-failed") +
      number("jobs / hour (10 min)", f.jobs_per_hour.toFixed(0), "throughput") +
      number("in the broker's queue", depth, "queue-depth") +
      "</div>" +
      `<div class="jobs-bar" title="jobs by state">${bar}</div>` +
      `<p class="muted">${f.samples} plans stored</p>` +
      workers;
  }

  // ---- models ----------------------------------------------------------------------------

  function drawModels(models) {
    if (!models.length) {
      $("models").innerHTML =
        '<p class="empty">No model yet: the trainer trains the first one when a trained ' +
        "campaign's first batch is planned.</p>";
      return;
    }
    $("models").innerHTML =
      '<div class="scroll"><table id="models-table"><tr><th>version</th><th>status</th>' +
      "<th>τ_w</th><th>champion's τ_w</th><th>training scenes</th></tr>" +
      models
        .map(
          (m) =>
            `<tr class="model"><td>v${m.version}</td>` +
            `<td class="text status status-${esc(m.status)}">${esc(m.status)}</td>` +
            `<td>${fixed(m.metrics.tau_w_median)}</td>` +
            `<td>${fixed(m.metrics.champion_tau_w_median)}</td>` +
            `<td>${m.training_scenes}</td></tr>` +
            `<tr class="why"><td colspan="5" class="why">${esc(m.campaign || "–")}, ` +
            `batch ${esc(m.metrics.batch)}: ${esc(m.reason)}</td></tr>`
        )
        .join("") +
      "</table></div>";
  }

  // ---- the polling loop ------------------------------------------------------------------

  function reportError(error) {
    const target = error.status === 404 ? "curve-empty" : null;
    if (target) {
      $("curve-panel").querySelector(".chart").hidden = true;
      showEmpty(target, error.message, true);
      $("preferences").hidden = true;
      showEmpty("preferences-empty", error.message, true);
      $("table2").innerHTML = `<p class="error">${esc(error.message)}</p>`;
    } else {
      $("updated").textContent = "not updated: " + error.message;
    }
  }

  async function refreshCampaign() {
    $("curve-panel").querySelector(".chart").hidden = false;
    drawCurve(await getJSON(api("/curve")));
    // the heavier panels: at once for a new selection, else when the campaign's plans changed,
    // at most every 15 s (Table 2 reads every sample of the campaign)
    const scenes = await getJSON(api("/scenes"));
    const key = JSON.stringify([state.campaign, scenes.map((s) => s.samples)]);
    const slow = Math.max(15000, 5000 * state.refresh);
    const due = key !== state.slowKey && Date.now() - state.slowAt > slow;
    if (state.dirty || due) {
      state.dirty = false;
      fillScenes(scenes);
      await refreshPatterns();
      drawTable2(await getJSON(api("/table2")));
      state.slowKey = key;
      state.slowAt = Date.now();
    }
  }

  function showNoCampaign() {
    $("curve-panel").querySelector(".chart").hidden = true;
    $("curve-caption").textContent = "";
    showEmpty(
      "curve-empty",
      "No campaign yet: create one with `mentalsim campaign create` or run `mentalsim up --demo`."
    );
    $("preferences").hidden = true;
    $("scene").disabled = true;
    showEmpty("preferences-empty", "No campaign yet.");
    $("table2").innerHTML = '<p class="empty">No campaign yet.</p>';
  }

  async function poll() {
    try {
      const [campaigns, factory, models] = await Promise.all([
        getJSON("/api/campaigns"),
        getJSON("/api/factory"),
        getJSON("/api/models"),
      ]);
      fillCampaigns(campaigns);
      drawFactory(factory);
      drawModels(models);
      if (state.campaign == null) showNoCampaign();
      else await refreshCampaign().catch(reportError);
      state.polls += 1;
      $("updated").textContent = "updated " + new Date().toLocaleTimeString();
    } catch (error) {
      reportError(error);
    } finally {
      setTimeout(poll, 1000 * state.refresh);
    }
  }

  getJSON("/api/config")
    .then((config) => {
      state.refresh = config.refresh_seconds;
    })
    .catch(() => {})
    .finally(poll);
})();
