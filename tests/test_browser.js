// The teaching page (examples/web/index.html) in a real headless Chromium, driven over the DevTools
// protocol: it loads, a slider moved by script changes the shape (the module's vertex checksum and
// the canvas's pixels), the match tab's network beats the rigid baseline on its pair, and a
// screenshot of each tab is kept in build/web/. Prints PASS / FAIL lines like the C tests.
//     node --experimental-websocket tests/test_browser.js [CHROMIUM]
// Needs build/web/shapeflow.wasm (make wasm), python3 (a static server) and Chromium.
"use strict";
const { spawn } = require("child_process");
const fs = require("fs");
const os = require("os");
const path = require("path");

const root = path.resolve(__dirname, "..");
const chromium = process.argv[2] || "chromium";
let failed = 0, passed = 0;
const check = (ok, name, detail) => {
  if (ok) { passed++; console.log("PASS " + name + (detail ? ": " + detail : "")); }
  else { failed++; console.log("FAIL " + name + (detail ? ": " + detail : "")); }
};

function waitFor(stream, re, ms, what) {
  return new Promise((resolve, reject) => {
    let buf = "";
    const t = setTimeout(() => reject(new Error(what + ": nothing after " + ms + " ms:\n" + buf)), ms);
    stream.on("data", (d) => {
      buf += d.toString();
      const m = buf.match(re);
      if (m) { clearTimeout(t); resolve(m); }
    });
  });
}

// a DevTools protocol session over one WebSocket
function cdp(url) {
  const ws = new WebSocket(url);
  let id = 0;
  const pending = new Map();
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.id && pending.has(m.id)) {
      const { resolve, reject } = pending.get(m.id);
      pending.delete(m.id);
      if (m.error) reject(new Error(JSON.stringify(m.error)));
      else resolve(m.result);
    }
  };
  const opened = new Promise((r, j) => { ws.onopen = r; ws.onerror = j; });
  return {
    opened,
    send(method, params = {}, sessionId) {
      return new Promise((resolve, reject) => {
        const msg = { id: ++id, method, params };
        if (sessionId) msg.sessionId = sessionId;
        pending.set(msg.id, { resolve, reject });
        ws.send(JSON.stringify(msg));
      });
    },
    close: () => ws.close(),
  };
}

async function main() {
  const port = 8000 + Math.floor(Math.random() * 1000);
  const server = spawn("python3", ["-m", "http.server", String(port), "--bind", "127.0.0.1"], { cwd: root, stdio: ["ignore", "pipe", "pipe"] });
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), "sf_chromium_"));
  const browser = spawn(chromium, ["--headless=new", "--no-sandbox", "--disable-gpu", "--remote-debugging-port=0",
    "--user-data-dir=" + profile, "--window-size=1100,900", "about:blank"], { stdio: ["ignore", "pipe", "pipe"] });
  const cleanup = async () => {
    try { browser.kill("SIGKILL"); } catch (e) {}
    try { server.kill(); } catch (e) {}
    await new Promise((r) => browser.once("exit", r).once("error", r));   // the profile is written until it exits
    try { fs.rmSync(profile, { recursive: true, force: true, maxRetries: 5 }); } catch (e) {}
  };
  try {
    await waitFor(server.stderr, /Serving HTTP|HTTP on/, 10000, "python3 -m http.server").catch(() => waitFor(server.stdout, /Serving HTTP/, 5000, "server"));
    const ws = (await waitFor(browser.stderr, /DevTools listening on (ws:\/\/\S+)/, 30000, chromium))[1];
    const c = cdp(ws);
    await c.opened;
    const { targetId } = await c.send("Target.createTarget", { url: "about:blank" });
    const { sessionId } = await c.send("Target.attachToTarget", { targetId, flatten: true });
    const send = (m, p) => c.send(m, p, sessionId);
    const evaluate = async (expr) => {
      const r = await send("Runtime.evaluate", { expression: expr, awaitPromise: true, returnByValue: true });
      if (r.exceptionDetails) throw new Error(expr + ": " + (r.exceptionDetails.exception ? r.exceptionDetails.exception.description : r.exceptionDetails.text));
      return r.result.value;
    };
    const shot = async (file) => {
      const r = await send("Page.captureScreenshot", { format: "png" });
      fs.mkdirSync(path.join(root, "build/web"), { recursive: true });
      fs.writeFileSync(path.join(root, "build/web", file), Buffer.from(r.data, "base64"));
      return "build/web/" + file;
    };
    await send("Page.enable");
    await send("Runtime.enable");
    await send("Emulation.setDeviceMetricsOverride", { width: 1100, height: 760, deviceScaleFactor: 1, mobile: false });
    await send("Page.navigate", { url: "http://127.0.0.1:" + port + "/examples/web/index.html" });
    // the page exposes window.shapeflow once its script ran; ready resolves when the model is in
    for (let i = 0; i < 100 && !(await evaluate("typeof window.shapeflow === 'object'")); i++) await new Promise((r) => setTimeout(r, 100));
    const t0 = Date.now();
    await evaluate("window.shapeflow.ready");
    check(true, "browser page loads the module and the flow model", (Date.now() - t0) + " ms");
    const pixels = "(() => { const d = document.getElementById('flow-canvas').getContext('2d').getImageData(0, 0, 480, 400).data;" +
      " let h = 2166136261; for (let i = 0; i < d.length; i++) h = Math.imul(h ^ d[i], 16777619) >>> 0; let ink = 0;" +
      " for (let i = 0; i < d.length; i += 4) ink += d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250; return [h, ink]; })()";
    const c0 = await evaluate("window.shapeflow.checksum()");
    const [h0, ink0] = await evaluate(pixels);
    check(ink0 > 2000, "browser draws the shape into the canvas", ink0 + " drawn pixels");
    await evaluate("window.shapeflow.setSlider(0, 3)");   // three steps of the first attribute, more
    const c1 = await evaluate("window.shapeflow.checksum()");
    const [h1, ink1] = await evaluate(pixels);
    check(c1 !== c0, "browser slider deforms the shape", "vertex checksum " + c0.toString(16) + " -> " + c1.toString(16));
    check(h1 !== h0 && ink1 > 2000, "browser slider changes the picture", "pixel hash " + h0.toString(16) + " -> " + h1.toString(16));
    await evaluate("window.shapeflow.setSlider(0, 0)");
    check((await evaluate("window.shapeflow.checksum()")) === c0, "browser slider back to 0 gives the input again");
    await evaluate("window.shapeflow.setSlider(3, -2)");
    console.log("  screenshot " + (await shot("browser_flow.png")));
    // the match tab: a generated pair, no fine-tuning, the network against the rigid baseline
    await evaluate("window.shapeflow.showTab('match')");
    const t1 = Date.now();
    const res = await evaluate("window.shapeflow.match()");
    check(res.net < res.rigid, "browser match tab: the network beats the rigid baseline",
      "error " + res.net.toFixed(3) + " against " + res.rigid.toFixed(3) + ", " + ((Date.now() - t1) / 1000).toFixed(1) + " s");
    console.log("  screenshot " + (await shot("browser_match.png")));
    c.close();
  } catch (e) {
    check(false, "browser test", e.message);
  } finally {
    await cleanup();
  }
  console.log(passed + " passed, " + failed + " failed");
  process.exit(failed ? 1 : 0);
}
main();
