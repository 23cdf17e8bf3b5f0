// Drives a headless Chromium on Rerun's web viewer and reports, once a second, how far the viewer has got.
// Started by benchmarks/live_viewer.py (which says how to install playwright-core); not a tool of its own.
//
//   node live_viewer.js CONFIG_JSON
//   CONFIG_JSON: {"url", "seconds", "sample_ms", "chromium", "width", "height", "shots": [[seconds, path], ...]}
//   and on stdin, one JSON object a line: {"shot": path} takes a screenshot after the next sample.
//
// Prints one JSON object per line: {"event": "open"|"sample"|"shot"|"error"|"done", "wall_ms", ...}, a sample
// every sample_ms.
// A sample reads the viewer's own state through the page's viewer handle (window._handle, set by the
// index page Rerun serves): viewer_state() is the encoded GetStateResponse of Rerun's viewer control
// API (rerun-sdk 0.41: recordings = field 3; in a recording, timelines = 2 {timeline = 1 {name = 1},
// time_range = 3 {start = 1, end = 2}}, the cursor = 3 {timeline = 1 {name = 1}, time = 3 {time = 1}}).
// "end" is the newest sim_time the viewer holds, "cursor" where its time cursor is (following: the same).
const { chromium } = require('playwright-core');
const readline = require('readline');

function varint(b, i) {
  let x = 0n, s = 0n;
  for (;;) { const c = b[i++]; x |= BigInt(c & 0x7f) << s; s += 7n; if (!(c & 0x80)) return [x, i]; }
}
function fields(b) {
  const out = []; let i = 0;
  while (i < b.length) {
    let k; [k, i] = varint(b, i);
    const f = Number(k >> 3n), w = Number(k & 7n);
    let v;
    if (w === 0) { [v, i] = varint(b, i); }
    else if (w === 2) { let n; [n, i] = varint(b, i); v = b.subarray(i, i + Number(n)); i += Number(n); }
    else if (w === 1) { v = b.subarray(i, i + 8); i += 8; }
    else if (w === 5) { v = b.subarray(i, i + 4); i += 4; }
    else throw new Error('protobuf wire type ' + w);
    out.push([f, v]);
  }
  return out;
}
const text = b => Buffer.from(b).toString('utf8');
function nameOf(message) { for (const [k, v] of fields(message)) if (k === 1) for (const [kk, vv] of fields(v)) if (kk === 1) return text(vv); return ''; }

function simTime(state) {
  const out = [];
  for (const [f, rec] of fields(state)) {
    if (f !== 3) continue;
    let id = '', end = null, cursor = null;
    for (const [g, v] of fields(rec)) {
      if (g === 1) id = text(v);
      if (g === 2 && nameOf(v) === 'sim_time') {
        for (const [h, w] of fields(v)) if (h === 3) for (const [k, x] of fields(w)) if (k === 2) end = Number(x);
      }
      if (g === 3 && nameOf(v) === 'sim_time') {
        for (const [h, w] of fields(v)) if (h === 3) for (const [k, x] of fields(w)) if (k === 1) cursor = Number(x);
      }
    }
    if (id.startsWith('Recording:')) out.push({ id, end_ns: end, cursor_ns: cursor });
  }
  return out;
}

(async () => {
  const cfg = JSON.parse(process.argv[2]);
  const say = o => console.log(JSON.stringify({ wall_ms: Date.now(), ...o }));
  const browser = await chromium.launch({
    executablePath: cfg.chromium, headless: true,
    args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
           '--enable-webgl', '--disable-background-networking', '--disable-component-update', '--disable-sync',
           '--disable-default-apps', '--no-first-run', '--mute-audio', '--disable-breakpad',
           '--disable-renderer-backgrounding', '--disable-background-timer-throttling'],
  });
  const page = await browser.newPage({ viewport: { width: cfg.width, height: cfg.height } });
  page.on('pageerror', e => say({ event: 'error', text: String(e).slice(0, 300) }));
  const t0 = Date.now();
  await page.goto(cfg.url, { waitUntil: 'load', timeout: 60000 });
  say({ event: 'open' });
  await page.waitForFunction(() => window._handle !== undefined, null, { timeout: 120000, polling: 200 });
  await page.evaluate(() => { window._frames = 0; const f = () => { window._frames++; requestAnimationFrame(f); }; requestAnimationFrame(f); });
  say({ event: 'started', after_ms: Date.now() - t0 });
  const shots = [...cfg.shots].sort((a, b) => a[0] - b[0]);
  const asked = [];
  readline.createInterface({ input: process.stdin }).on('line', line => { try { asked.push(JSON.parse(line).shot); } catch (e) {} });
  while ((Date.now() - t0) / 1000 < cfg.seconds) {
    const before = Date.now();
    const r = await page.evaluate(() => ({ now: Date.now(), frames: window._frames, state: Array.from(window._handle.viewer_state()) }));
    say({ event: 'sample', page_ms: r.now, eval_ms: Date.now() - before, frames: r.frames,
          recordings: simTime(Uint8Array.from(r.state)) });
    while (asked.length || (shots.length && (Date.now() - t0) / 1000 >= shots[0][0])) {
      const path = asked.length ? asked.shift() : shots.shift()[1];
      const s0 = Date.now();
      await page.screenshot({ path, timeout: 120000 });
      say({ event: 'shot', path, took_ms: Date.now() - s0 });
    }
    await page.waitForTimeout(Math.max(0, cfg.sample_ms - (Date.now() - before)));
  }
  await browser.close();
  say({ event: 'done' });
  process.exit(0);  // stdin (the screenshot requests) would keep node alive
})().catch(e => { console.log(JSON.stringify({ wall_ms: Date.now(), event: 'error', text: String(e).slice(0, 500) })); process.exit(1); });
