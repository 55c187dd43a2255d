// The mentalsim dashboard: polls the JSON under /api and draws six panels. Plain JS, no build
// step; Chart.js (static/vendor) draws the learning curve and the histogram, our own SVG the
// heat map and the scene. window.mentalsimDashboard exposes the state for the browser tests.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";
  const ACCENT = "#1f5f8b";
  const GOOD = "#2e7d32";
  const BAD = "#c62828";
  const WORKER_STATES = {
    working: "working",
    paused_load: "paused for load",
    outside_window: "outside the time window",
    starting: "starting",
    stopped: "stopped",
    lost: "lost (no heartbeat)",
  };
  const HISTOGRAM_ROWS = 10;
  const TABLE2_PAGE = 20; // scenes per page of Table 2
  const STATE_COLOURS = {
    working: GOOD,
    paused_load: "#ef6c00",
    outside_window: "#7e57c2",
    starting: "#9aa7b3",
    lost: BAD,
  };

  const query = new URLSearchParams(location.search);
  const state = {
    campaign: query.get("campaign"),
    // a scene given in the address (a failed job's link): the preference and replay panels'
    scene: query.get("scene") == null || query.get("scene") === "" ? null : Number(query.get("scene")),
    table2: { data: null, sort: "scene", desc: false, page: 0 },
    showStopped: false,
    history: null,
    historyAt: 0,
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

  // A selector's options, [value, text] pairs, replaced only when they change: replacing them
  // on every refresh would close its open list.
  function setOptions(select, options) {
    const key = JSON.stringify(options);
    if (select.dataset.key === key) return;
    select.replaceChildren(...options.map(([value, text]) => new Option(text, value)));
    select.dataset.key = key;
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
    setOptions(select, options);
    select.value = state.campaign == null ? "" : state.campaign;
    select.disabled = !campaigns.length;
  }

  $("campaign").addEventListener("change", (event) => {
    state.campaign = event.target.value;
    state.scene = null;
    state.table2 = { data: null, sort: state.table2.sort, desc: state.table2.desc, page: 0 };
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
    setOptions(select, options);
    if (state.scene != null) select.value = String(state.scene);
    select.disabled = !scenes.length;
  }

  async function refreshPatterns() {
    if (state.scene == null) {
      $("preferences").hidden = true;
      showEmpty("preferences-empty", "No scene yet.");
      return;
    }
    let pattern;
    try {
      pattern = await getJSON(api(`/scenes/${state.scene}/patterns`));
    } catch (error) {
      if (error.status !== 422) throw error;
      // a stored scene that is not valid (a failed job's: an unknown object type) says why
      $("preferences").hidden = true;
      showEmpty("preferences-empty", `Scene ${state.scene} cannot be drawn: ${error.message}`, true);
      return;
    }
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

  // Scenes as rows, TABLE2_PAGE per page, sorted by the clicked column; the campaign's total
  // and the paper's total below every page. A pruned column per rule the server names
  // (table.prune_rules: the planner's PRUNE_RULES, in Table 2's order).
  const cost = (c) => (c.mean == null ? "–" : `${fixed(c.mean)} ± ${fixed(c.std)}`);
  const table2Columns = (table) => [
    ["scene", "scene", (c) => c.scene, (c) => (c.scene == null ? "" : c.scene)],
    ["repetitions", "repetitions", (c) => c.repetitions, (c) => (c.repetitions == null ? "" : c.repetitions)],
    ["first", "cost per node, first-ranked", (c) => c.first_cost_per_node.mean, (c) => cost(c.first_cost_per_node)],
    ["second", "cost per node, second-ranked", (c) => c.second_cost_per_node.mean, (c) => cost(c.second_cost_per_node)],
    ["pruned", "pruned, total", (c) => c.pruned.total, (c) => percent(c.pruned.total)],
    ...table.prune_rules.map(({ key, title }) => [key, title, (c) => c.pruned[key], (c) => percent(c.pruned[key])]),
    ["significant", "significant movement", (c) => c.significant, (c) => percent(c.significant)],
  ];

  function sortedScenes(t, columns) {
    const column = columns.find(([key]) => key === t.sort) || columns[0];
    const value = column[2];
    const sign = t.desc ? -1 : 1;
    return [...t.data.scenes].sort((a, b) => {
      const [x, y] = [value(a), value(b)];
      if (x == null || y == null) return x == null ? (y == null ? a.scene - b.scene : 1) : -1;
      return sign * (x - y) || a.scene - b.scene; // missing values last, ties by scene
    });
  }

  function drawTable2(table) {
    const t = state.table2;
    if (table) t.data = table;
    table = t.data;
    if (!table.scenes.length) {
      $("table2").innerHTML = '<p class="empty">No plan stored yet for this campaign.</p>';
      return;
    }
    const pages = Math.ceil(table.scenes.length / TABLE2_PAGE);
    t.page = Math.max(0, Math.min(t.page, pages - 1));
    const columns = table2Columns(table);
    const rows = sortedScenes(t, columns).slice(t.page * TABLE2_PAGE, (t.page + 1) * TABLE2_PAGE);
    const head =
      "<thead><tr>" +
      columns.map(([key, name]) => {
        const sorted = key === t.sort ? (t.desc ? " sorted-desc" : " sorted-asc") : "";
        return `<th class="sortable${sorted}" data-sort="${key}" title="sort by ${esc(name)}">${esc(name)}</th>`;
      }).join("") +
      "</tr></thead>";
    const line = (c, cls, first) =>
      `<tr class="${cls}"${cls === "scene" ? ` data-scene="${c.scene}"` : ""}>` +
      columns.map(([, , , text], i) => `<td>${esc(i === 0 ? first(c) : text(c))}</td>`).join("") +
      "</tr>";
    const body = "<tbody>" + rows.map((c) => line(c, "scene", (r) => r.scene)).join("") + "</tbody>";
    const foot =
      "<tfoot>" +
      line(table.total, "total", () => `total (${table.scenes.length} scenes)`) +
      line(table.paper_total, "paper-total", () => "paper total") +
      "</tfoot>";
    const pager =
      `<div class="pager"><button type="button" id="table2-prev"${t.page ? "" : " disabled"}>◀ previous</button>` +
      `<span id="table2-page">page ${t.page + 1} of ${pages}, scenes ` +
      `${t.page * TABLE2_PAGE + 1}–${t.page * TABLE2_PAGE + rows.length} of ${table.scenes.length}</span>` +
      `<button type="button" id="table2-next"${t.page + 1 < pages ? "" : " disabled"}>next ▶</button>` +
      '<span class="muted">click a column to sort</span></div>';
    $("table2").innerHTML =
      pager + `<div class="scroll"><table id="table2-table">${head}${body}${foot}</table></div>`;
  }

  $("table2").addEventListener("click", (event) => {
    const t = state.table2;
    if (!t.data) return;
    const th = event.target.closest("th[data-sort]");
    if (th) {
      t.desc = t.sort === th.dataset.sort ? !t.desc : false;
      t.sort = th.dataset.sort;
      t.page = 0;
    } else if (event.target.id === "table2-prev") t.page -= 1;
    else if (event.target.id === "table2-next") t.page += 1;
    else return;
    drawTable2();
  });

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
    // workers stopped or lost for longer than fold_after_seconds: behind a toggle
    const folded = f.workers.filter((w) => w.folded).length;
    const listed = f.workers.filter((w) => state.showStopped || !w.folded);
    const hours = (f.fold_after_seconds || 3600) / 3600;
    const toggle = folded
      ? `<p><button type="button" class="link" id="workers-fold">${state.showStopped ? "hide" : "show"} ` +
        `${folded} stopped worker${folded === 1 ? "" : "s"}</button> ` +
        `<span class="muted">(stopped or lost more than ${hours} h ago)</span></p>`
      : "";
    const workers = f.workers.length
      ? "<div class=\"scroll\"><table id=\"workers-table\"><tr><th>worker</th><th>state</th><th>heartbeat</th>" +
        "<th>host CPU</th><th>others</th></tr>" +
        listed
          .map((w) => {
            const cpu = w.host_cpu == null ? 0 : Math.min(100, w.host_cpu);
            const silent = w.state !== "stopped" && w.heartbeat_age > 60 ? " (silent)" : "";
            return (
              `<tr${w.folded ? ' class="folded"' : ""}><td class="text">${esc(w.name)}</td>` +
              `<td class="text state-${esc(w.state)}">${esc(WORKER_STATES[w.state] || w.state)}${silent}</td>` +
              `<td>${w.heartbeat_age.toFixed(0)} s ago</td>` +
              `<td><span class="cpu"><span style="width:${cpu}%"></span></span> ${fixed(w.host_cpu, 0)} %</td>` +
              `<td>${fixed(w.other_cpu, 0)} %</td></tr>`
            );
          })
          .join("") +
        "</table></div>" +
        toggle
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

  $("factory").addEventListener("click", (event) => {
    if (event.target.id !== "workers-fold") return;
    state.showStopped = !state.showStopped;
    if (state.factory) drawFactory(state.factory);
  });

  // ---- the night's history ---------------------------------------------------------------

  function clock(iso) {
    return new Date(iso).toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" });
  }

  function historyChart(id, key, datasets, stacked, yTitle) {
    if (state.charts[key]) return state.charts[key];
    state.charts[key] = new Chart($(id), {
      type: "bar",
      data: { labels: [], datasets },
      options: {
        animation: false,
        maintainAspectRatio: false,
        interaction: { mode: "index", intersect: false },
        scales: {
          x: { stacked, ticks: { maxTicksLimit: 12, autoSkip: true } },
          y: { stacked, beginAtZero: true, title: { display: true, text: yTitle } },
          ...(stacked ? {} : { jobs: { position: "right", beginAtZero: true, grid: { drawOnChartArea: false },
                                       title: { display: true, text: "jobs" }, ticks: { precision: 0 } } }),
        },
        plugins: {
          legend: { labels: { boxWidth: 12 } },
          tooltip: {
            callbacks: {
              label: (ctx) => `${ctx.dataset.label}: ${stacked ? fixed(ctx.parsed.y, 2) : ctx.parsed.y}`,
            },
          },
        },
      },
    });
    return state.charts[key];
  }

  function drawHistory(h) {
    state.history = h;
    const labels = h.buckets.map(clock);
    const through = historyChart("throughput-chart", "throughput", [
      { key: "plans", label: "plans stored", data: [], backgroundColor: ACCENT },
      { key: "done", label: "jobs done", yAxisID: "jobs", data: [], backgroundColor: GOOD },
      { key: "failed", label: "jobs failed", yAxisID: "jobs", data: [], backgroundColor: BAD },
    ], false, "plans");
    through.data.labels = labels;
    for (const d of through.data.datasets) d.data = h.throughput[d.key];
    through.update("none");
    const states = historyChart(
      "worker-states-chart", "workerStates",
      Object.keys(h.workers).map((key) => ({
        key, label: WORKER_STATES[key] || key, data: [], backgroundColor: STATE_COLOURS[key] || "#999",
        barPercentage: 1, categoryPercentage: 1,
      })),
      true, "workers"
    );
    states.data.labels = labels;
    for (const d of states.data.datasets) d.data = h.workers[d.key];
    states.update("none");
    const plans = h.throughput.plans.reduce((a, b) => a + b, 0);
    const hours = Math.round((h.buckets.length * h.bucket_seconds) / 360) / 10;
    $("history-caption").textContent =
      `last ${hours} h: ${plans} plans stored, ${h.throughput.done.reduce((a, b) => a + b, 0)} jobs done, ` +
      `${h.throughput.failed.reduce((a, b) => a + b, 0)} failed; ${h.failed_total} failed ` +
      `job${h.failed_total === 1 ? "" : "s"} in all`;
    $("failed-jobs").innerHTML = h.failed.length
      ? '<table id="failed-table"><tr><th>job</th><th class="text">finished</th><th class="text">scene</th>' +
        '<th>attempts</th><th class="text">reason</th></tr>' +
        h.failed
          .map((j) => {
            const href = `?campaign=${encodeURIComponent(j.campaign)}&scene=${j.scene}#replay-panel`;
            return (
              `<tr data-job="${j.job}"><td>${j.job}</td><td class="text">${j.finished_at ? esc(new Date(j.finished_at).toLocaleString()) : "–"}</td>` +
              `<td class="text"><a class="scene-link" href="${esc(href)}">${esc(j.campaign)}, scene ${j.scene}` +
              `${j.variant ? ` (variant ${j.variant})` : ""}</a></td><td>${j.attempts}</td>` +
              `<td class="reason">${esc(j.error || "no reason stored")}</td></tr>`
            );
          })
          .join("") +
        "</table>"
      : '<p class="empty">No failed job.</p>';
    $("state-changes").innerHTML = h.changes.length
      ? '<table id="changes-table"><tr><th class="text">at</th><th class="text">worker</th><th class="text">became</th></tr>' +
        h.changes
          .map(
            (c) =>
              `<tr><td class="text">${esc(new Date(c.at).toLocaleString())}</td><td class="text">${esc(c.worker)}</td>` +
              `<td class="text state-${esc(c.state)}">${esc(WORKER_STATES[c.state] || c.state)}</td></tr>`
          )
          .join("") +
        "</table>"
      : '<p class="empty">No worker state change in this time.</p>';
  }

  async function refreshHistory() {
    // a day of jobs and state changes: at most every 10 s
    const every = Math.max(10000, 2000 * state.refresh);
    if (state.history && Date.now() - state.historyAt < every) return;
    state.historyAt = Date.now();
    drawHistory(await getJSON("/api/history"));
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
      state.factory = factory;
      drawFactory(factory);
      await refreshHistory();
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
