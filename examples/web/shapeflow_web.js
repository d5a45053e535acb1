// The teaching page's glue: loads build/web/shapeflow.wasm (make wasm) and the two models, wires the
// sliders and the match button, and exposes window.shapeflow for tests (tests/test_browser.js).
"use strict";
(function () {
  const WASM = "../../build/web/shapeflow.wasm";
  const FLOW_MODEL = "../../tools/models/chair-E1-16.safetensors";
  const MATCH_MODEL = "../../tools/models/match.safetensors";
  let wasm = null, state = 0;
  const steps = [0, 0, 0, 0, 0];

  // The module is a WASI reactor that only needs a clock and (for error messages it never
  // prints here) stdout; everything else is refused.
  function wasiImports() {
    const nosys = () => 52;   // ENOSYS
    return {
      wasi_snapshot_preview1: {
        clock_time_get: (id, precision, out) => {
          const ns = BigInt(Math.round(performance.now() * 1e6));
          new DataView(wasm.memory.buffer).setBigUint64(out, ns, true);
          return 0;
        },
        fd_write: (fd, iovs, n, written) => {
          const dv = new DataView(wasm.memory.buffer);
          let total = 0, text = "";
          for (let i = 0; i < n; i++) {
            const p = dv.getUint32(iovs + 8 * i, true), len = dv.getUint32(iovs + 8 * i + 4, true);
            text += new TextDecoder().decode(new Uint8Array(wasm.memory.buffer, p, len));
            total += len;
          }
          if (text) console.log(text);
          dv.setUint32(written, total, true);
          return 0;
        },
        fd_close: nosys, fd_seek: nosys,
      },
    };
  }

  const cstr = (p) => {
    const b = new Uint8Array(wasm.memory.buffer, p);
    let n = 0;
    while (b[n]) n++;
    return new TextDecoder().decode(b.subarray(0, n));
  };
  const message = () => cstr(wasm.web_message(state));

  async function loadBytes(url) {
    const r = await fetch(url);
    if (!r.ok) throw new Error(url + ": " + r.status);
    const bytes = new Uint8Array(await r.arrayBuffer());
    const p = wasm.web_alloc(bytes.length);
    new Uint8Array(wasm.memory.buffer, p, bytes.length).set(bytes);
    return [p, bytes.length];
  }

  function draw(canvas, ptr, w, h) {
    if (!ptr) throw new Error(message());
    const px = new Uint8ClampedArray(wasm.memory.buffer, ptr, w * h * 4);
    canvas.getContext("2d").putImageData(new ImageData(new Uint8ClampedArray(px), w, h), 0, 0);
  }

  const flowCanvas = document.getElementById("flow-canvas");
  function renderFlow() {
    const az = +document.getElementById("azimuth").value;
    draw(flowCanvas, wasm.web_flow_render(state, flowCanvas.width, flowCanvas.height, az, 20), flowCanvas.width, flowCanvas.height);
  }
  function deform() {
    const t0 = performance.now();
    const p = wasm.web_alloc(4 * 5);
    new Int32Array(wasm.memory.buffer, p, 5).set(steps);
    const rc = wasm.web_flow_deform(state, p);
    wasm.web_free(p);
    if (rc < 0) throw new Error(message());
    const ms = performance.now() - t0;
    renderFlow();
    document.getElementById("flow-status").textContent =
      "steps " + JSON.stringify(steps) + ": deformed in " + ms.toFixed(0) + " ms\nvertex checksum " + (wasm.web_flow_checksum(state) >>> 0).toString(16);
  }
  function setShape(id) {
    if (wasm.web_flow_shape(state, id) < 0) throw new Error(message());
    deform();
  }

  async function start() {
    const { instance } = await WebAssembly.instantiateStreaming(fetch(WASM), wasiImports()).catch(async () =>
      WebAssembly.instantiate(await (await fetch(WASM)).arrayBuffer(), wasiImports()));
    wasm = instance.exports;
    wasm._initialize();
    state = wasm.web_create();
    const [fp, fn] = await loadBytes(FLOW_MODEL);
    if (wasm.web_flow_load(state, fp, fn) < 0) throw new Error(message());
    wasm.web_free(fp);
    const box = document.getElementById("sliders");
    for (let a = 0; a < 5; a++) {
      const name = cstr(wasm.web_flow_attribute(state, a));
      const l = document.createElement("label");
      l.innerHTML = name + ' <input type="range" min="-3" max="3" step="1" value="0" id="attr-' + a + '"> <span id="attr-v-' + a + '">0</span>';
      box.appendChild(l);
      l.querySelector("input").addEventListener("input", (e) => {
        steps[a] = +e.target.value;
        document.getElementById("attr-v-" + a).textContent = steps[a];
        deform();
      });
    }
    document.getElementById("azimuth").addEventListener("input", renderFlow);
    document.getElementById("shape-id").addEventListener("change", (e) => setShape(+e.target.value));
    setShape(+document.getElementById("shape-id").value);
  }

  let matchLoaded = false;
  async function match() {
    const status = document.getElementById("match-status");
    status.textContent = "generating the pair and matching it (10-30 s; the first time also builds the body template) ...";
    await new Promise((r) => setTimeout(r, 30));
    if (!matchLoaded) {
      const [mp, mn] = await loadBytes(MATCH_MODEL);
      if (wasm.web_match_load(state, mp, mn) < 0) throw new Error(message());
      wasm.web_free(mp);
      matchLoaded = true;
    }
    const t0 = performance.now();
    const seed = +document.getElementById("pair-seed").value, verts = +document.getElementById("pair-verts").value;
    const ft = +document.getElementById("pair-ft").value;
    if (wasm.web_match_run(state, seed, verts, ft) < 0) throw new Error(message());
    const c = document.getElementById("match-canvas");
    draw(c, wasm.web_match_render(state, c.width / 2, c.height), c.width, c.height);
    const res = { net: wasm.web_match_error(state, 0), rigid: wasm.web_match_error(state, 1), seconds: (performance.now() - t0) / 1000 };
    status.textContent = "mean geodesic error (x sqrt(area)): network " + res.net.toFixed(3) + ", rigid baseline " +
      res.rigid.toFixed(3) + "\n" + res.seconds.toFixed(1) + " s in this browser (one thread)";
    return res;
  }

  function showTab(which) {
    for (const t of ["flow", "match"]) {
      document.getElementById("tab-" + t).classList.toggle("on", t === which);
      document.getElementById("pane-" + t).classList.toggle("on", t === which);
    }
  }
  document.getElementById("tab-flow").onclick = () => showTab("flow");
  document.getElementById("tab-match").onclick = () => showTab("match");
  document.getElementById("match-go").onclick = () => match().catch((e) => (document.getElementById("match-status").textContent = "error: " + e.message));

  const ready = start().catch((e) => {
    document.getElementById("flow-status").textContent = "error: " + e.message;
    throw e;
  });
  // for tests: move a slider as a user would, read the vertex checksum, run the match tab
  window.shapeflow = {
    ready,
    setSlider(a, v) {
      const s = document.getElementById("attr-" + a);
      s.value = v;
      s.dispatchEvent(new Event("input"));
    },
    checksum: () => wasm.web_flow_checksum(state) >>> 0,
    showTab,
    match,
  };
})();
