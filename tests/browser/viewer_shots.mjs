// Opens the job viewer page in Debian's Chromium (playwright-core), waits for window.__viewer.ready, reads the bone
// count from the DOM, moves the timeline slider to each time given and screenshots the 3D view there.
// Usage: node viewer_shots.mjs URL OUTDIR T0,T1,... [CHROMIUM]  -> prints {boneText, viewer, video, shots, console}
import { mkdtempSync, rmSync } from 'node:fs';
import { createRequire } from 'node:module';
import { tmpdir } from 'node:os';
import path from 'node:path';

const require = createRequire(new URL('../../services/assets/node/package.json', import.meta.url));
const { chromium } = require('playwright-core');

const [url, outDir, timesArg, executablePath = '/usr/bin/chromium'] = process.argv.slice(2);
const userDataDir = mkdtempSync(path.join(tmpdir(), 'p3d-chromium-'));
const context = await chromium.launchPersistentContext(userDataDir, {
  executablePath,
  headless: true,
  viewport: { width: 800, height: 500 },
  args: [
    '--headless', '--no-sandbox', '--disable-quic', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
    '--ignore-gpu-blocklist', '--autoplay-policy=no-user-gesture-required',
  ],
});
const messages = [];
try {
  const page = await context.newPage();
  page.on('console', (m) => { if (m.type() === 'error' || m.type() === 'warning') messages.push(`${m.type()}: ${m.text()}`); });
  page.on('response', (r) => { if (r.status() >= 400) messages.push(`http ${r.status()}: ${r.url()}`); });
  page.on('pageerror', (e) => messages.push(`pageerror: ${e.message}`));
  await page.goto(url);
  await page.waitForFunction(() => window.__viewer && window.__viewer.ready, null, { timeout: 60000 });
  const viewer = await page.evaluate(() => ({ ...window.__viewer, setTime: undefined, setPlaying: undefined }));
  const boneText = await page.textContent('#bone-count');
  const video = await page.evaluate(() => {
    const v = document.getElementById('video');
    return { src: v.getAttribute('src'), shown: document.getElementById('side').classList.contains('shown') };
  });
  const shots = [];
  for (const t of timesArg.split(',').map(Number)) {
    // drive the real timeline control: the page pauses and seeks on 'input'
    await page.evaluate((t) => {
      const s = document.getElementById('timeline');
      s.value = String(t);
      s.dispatchEvent(new Event('input', { bubbles: true }));
    }, t);
    await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))));
    const file = path.join(outDir, `shot-${t}.png`);
    await page.locator('#view canvas').screenshot({ path: file });
    shots.push({ time: t, file, label: await page.textContent('#time') });
  }
  process.stdout.write(JSON.stringify({ boneText, viewer, video, shots, console: messages }));
} finally {
  await context.close();
  rmSync(userDataDir, { recursive: true, force: true });
}
