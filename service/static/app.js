// The fem-strain web page: fills the method/field choices from /v1/methods, posts the two files to
// /v1/strain/plot (output=json) and shows the PNG map and the summary table. No build step.
// Everything from the server or the user is inserted with textContent, never as HTML.
"use strict";

const $ = (id) => document.getElementById(id);
let METHODS = null;

function setStatus(text, isError) {
  const s = $("status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

function fmt(v) {
  if (v === null || v === undefined) return "–";
  if (typeof v !== "number") return String(v);
  if (Number.isInteger(v)) return String(v);
  return Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(3) : v.toPrecision(4);
}

function fillFields() {
  const m = METHODS.methods.find((x) => x.name === $("method").value);
  const sel = $("field");
  const keep = sel.value || "E12";
  sel.replaceChildren();
  for (const name of m.fields) {
    const info = METHODS.fields[name];
    if (!info || info.kind !== "scalar") continue;
    const o = document.createElement("option");
    o.value = name;
    o.textContent = name;
    o.title = info.description;
    sel.appendChild(o);
  }
  sel.value = [...sel.options].some((o) => o.value === keep) ? keep : sel.options[0].value;
  const box = $("options");
  box.replaceChildren();
  for (const opt of m.options) {
    const label = document.createElement("label");
    label.title = opt.description;
    label.append(`${opt.name} (${opt.type})`);
    let input;
    if (opt.choices) {
      input = document.createElement("select");
      for (const c of opt.choices) {
        const o = document.createElement("option");
        o.value = String(c);
        o.textContent = String(c);
        input.appendChild(o);
      }
      input.value = String(opt.default);
    } else {
      input = document.createElement("input");
      input.placeholder = opt.default === null ? "none" : String(opt.default);
    }
    input.dataset.option = opt.name;
    input.dataset.default = opt.default === null ? "" : String(opt.default);
    label.appendChild(input);
    box.appendChild(label);
  }
}

async function loadMeta() {
  const [m, f] = await Promise.all([fetch("/v1/methods"), fetch("/v1/formats")]);
  METHODS = await m.json();
  const formats = (await f.json()).formats;
  $("formats").textContent = formats.map((x) => `${x.name} (${x.extensions.join(" ")})`).join(", ");
  const sel = $("method");
  sel.replaceChildren();
  for (const meth of METHODS.methods) {
    const o = document.createElement("option");
    o.value = meth.name;
    o.textContent = `${meth.name}: ${meth.description}`.slice(0, 90);
    sel.appendChild(o);
  }
  fillFields();
}

function showResult(doc) {
  $("result").hidden = false;
  $("result-title").textContent =
    `${doc.field} by ${doc.method}: ${doc.n_particles} particles, ${doc.n_invalid} without a value, ${doc.elapsed_s.toFixed(2)} s`;
  $("map").src = "data:image/png;base64," + doc.image_png_base64;
  const body = $("summary").querySelector("tbody");
  body.replaceChildren();
  for (const [name, s] of Object.entries(doc.summary)) {
    const tr = document.createElement("tr");
    tr.dataset.field = name;
    for (const v of [name, s.count, s.min, s.max, s.mean, s.median, s.std]) {
      const td = document.createElement("td");
      td.textContent = fmt(v);
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  const ul = $("warnings");
  ul.replaceChildren();
  for (const w of doc.warnings) {
    const li = document.createElement("li");
    li.textContent = w;
    ul.appendChild(li);
  }
}

async function submit(ev) {
  if (ev) ev.preventDefault();
  const ref = $("reference").files[0];
  const cur = $("current").files[0];
  if (!ref || !cur) {
    setStatus("choose both files", true);
    return;
  }
  const data = new FormData();
  data.append("reference", ref, ref.name);
  data.append("current", cur, cur.name);
  data.append("method", $("method").value);
  data.append("field", $("field").value);
  data.append("configuration", $("configuration").value);
  data.append("output", "json");
  if ($("common_only").checked) data.append("common_only", "true");
  for (const input of $("options").querySelectorAll("[data-option]")) {
    const v = input.value.trim();
    if (v !== "" && v !== input.dataset.default) data.append(input.dataset.option, v);
  }
  document.body.dataset.state = "running";
  $("submit").disabled = true;
  setStatus("computing…");
  try {
    const r = await fetch("/v1/strain/plot", { method: "POST", body: data, headers: { Accept: "application/json" } });
    const doc = await r.json();
    if (!r.ok) {
      const e = doc.error || { code: r.status, message: r.statusText };
      setStatus(`${r.status} ${e.code}: ${e.message}`, true);
      document.body.dataset.state = "error";
      return;
    }
    showResult(doc);
    setStatus("done");
    document.body.dataset.state = "done";
  } catch (err) {
    setStatus(String(err), true);
    document.body.dataset.state = "error";
  } finally {
    $("submit").disabled = false;
  }
}

// ?demo=1: make two small CSV snapshots (a jittered grid and the same grid cut by a dipping shear band),
// put them in the file inputs and submit through the same path as a user would.
function demoFiles() {
  const nx = 24, ny = 12;
  let ref = "id,x,y\n", cur = "id,x,y\n";
  let id = 1, seed = 7;
  const rnd = () => ((seed = (seed * 16807) % 2147483647) / 2147483647 - 0.5) * 0.3;
  for (let j = 0; j < ny; j++) {
    for (let i = 0; i < nx; i++) {
      const X = (i + rnd()) * 0.01, Y = (j + rnd()) * 0.01;
      ref += `${id},${X},${Y}\n`;
      const slip = 0.012 * (1 + Math.tanh((Y - 0.055 + 0.4 * (X - 0.12)) / 0.012));
      cur += `${id},${X + slip},${Y + 0.4 * slip}\n`;
      id++;
    }
  }
  return [new File([ref], "demo_reference.csv", { type: "text/csv" }),
          new File([cur], "demo_current.csv", { type: "text/csv" })];
}

async function main() {
  $("strain-form").addEventListener("submit", submit);
  $("method").addEventListener("change", fillFields);
  try {
    await loadMeta();
  } catch (err) {
    setStatus("cannot reach the service: " + err, true);
    return;
  }
  document.body.dataset.state = "ready";
  if (new URLSearchParams(location.search).get("demo") === "1") {
    const [r, c] = demoFiles();
    for (const [id, file] of [["reference", r], ["current", c]]) {
      const dt = new DataTransfer();
      dt.items.add(file);
      $(id).files = dt.files;
    }
    await submit();
  }
}

main();
