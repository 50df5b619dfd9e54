"use strict";
const DATA = JSON.parse(document.getElementById("cards").textContent);
const COLUMNS = JSON.parse(document.getElementById("columns").textContent);
const state = {};
function fmt(v, numeric) {
  if (v === null || v === undefined || v === "") return "\u2014";
  return numeric && typeof v === "number" && !Number.isInteger(v) ? v.toFixed(2) : String(v);
}
function compare(a, b, numeric, dir) {  // missing values last in either direction
  const na = a === null || a === undefined || a === "", nb = b === null || b === undefined || b === "";
  if (na || nb) return na === nb ? 0 : (na ? 1 : -1);
  const x = a === "inf" ? Infinity : a, y = b === "inf" ? Infinity : b;  // a bound that is not finite: largest
  return (numeric ? (x === y ? 0 : x - y) : String(a).localeCompare(String(b))) * dir;
}
function render(group) {
  const s = state[group.id];
  const tbody = document.getElementById("body-" + group.id);
  tbody.textContent = "";
  const needle = document.getElementById("filter").value.trim().toLowerCase();
  let rows = group.entries.filter(e => !needle || String(e.row.name).toLowerCase().includes(needle)
                                    || String(e.card.defense).toLowerCase().includes(needle));
  if (s.key !== null) {
    const numeric = COLUMNS.find(c => c[0] === s.key)[2];
    rows = rows.slice().sort((x, y) => compare(x.row[s.key], y.row[s.key], numeric, s.dir));
  }
  for (const e of rows) {
    const tr = document.createElement("tr");
    tr.className = "entry";
    tr.dataset.defense = e.card.defense;
    for (const [key, , numeric] of COLUMNS) {
      const td = document.createElement("td");
      if (!numeric) td.className = "text";
      td.textContent = fmt(e.row[key], numeric);
      tr.appendChild(td);
    }
    const detail = document.createElement("tr");
    detail.className = "card";
    detail.hidden = true;
    const td = document.createElement("td");
    td.colSpan = COLUMNS.length;
    if (e.figure) {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.src = "data:image/png;base64," + e.figure;
      img.alt = "worst attacked scenario of " + e.card.name;
      img.style.maxWidth = "26em";
      const cap = document.createElement("figcaption");
      const w = e.card.worst_scenario || {};
      cap.textContent = "The exported scenario this defense is hurt most by: " + w.scenario_id + " under the "
        + w.attack + " attack (+" + Number(w.added_ade_m).toFixed(2) + " m ADE, worst of " + w.among + ").";
      fig.appendChild(img);
      fig.appendChild(cap);
      td.appendChild(fig);
    }
    if (e.links.length) {
      const p = document.createElement("p");
      p.className = "runs";
      p.textContent = "MLflow runs: ";
      for (const l of e.links) {
        const a = document.createElement("a");
        a.href = l.href;
        a.textContent = l.run.slice(0, 8);
        a.title = l.run;
        p.appendChild(a);
        p.appendChild(document.createTextNode(" "));
      }
      td.appendChild(p);
    }
    const pre = document.createElement("pre");
    pre.textContent = JSON.stringify(e.card, null, 1);
    td.appendChild(pre);
    detail.appendChild(td);
    tr.addEventListener("click", () => { detail.hidden = !detail.hidden; });
    tbody.appendChild(tr);
    tbody.appendChild(detail);
  }
  document.querySelectorAll("#table-" + group.id + " th").forEach(th => {
    th.classList.remove("asc", "desc");
    if (th.dataset.key === s.key) th.classList.add(s.dir > 0 ? "asc" : "desc");
  });
  document.getElementById("count-" + group.id).textContent = rows.length + " of " + group.entries.length + " entries";
}
function build() {
  const root = document.getElementById("groups");
  for (const group of DATA) {
    state[group.id] = {key: null, dir: 1};
    const h2 = document.createElement("h2");
    h2.textContent = group.dataset + " (preset " + group.preset + ", predictor " + group.model + ")" +
      (group.fixture ? ": CI fixture, not a result" : "");
    const note = document.createElement("p");
    note.className = "note";
    note.textContent = "Ranked by " + (group.entries[0] ? group.entries[0].row.ranked_by : "") + ". ";
    const count = document.createElement("span");
    count.id = "count-" + group.id;
    note.appendChild(count);
    const table = document.createElement("table");
    table.id = "table-" + group.id;
    const thead = document.createElement("thead");
    const tr = document.createElement("tr");
    for (const [key, header, numeric] of COLUMNS) {
      const th = document.createElement("th");
      th.textContent = header;
      th.dataset.key = key;
      if (!numeric) th.className = "text";
      th.addEventListener("click", () => {
        const s = state[group.id];
        s.dir = s.key === key ? -s.dir : 1;
        s.key = key;
        render(group);
      });
      tr.appendChild(th);
    }
    thead.appendChild(tr);
    const tbody = document.createElement("tbody");
    tbody.id = "body-" + group.id;
    table.appendChild(thead);
    table.appendChild(tbody);
    root.appendChild(h2);
    root.appendChild(note);
    root.appendChild(table);
    render(group);
  }
  document.getElementById("filter").addEventListener("input", () => DATA.forEach(render));
}
build();
