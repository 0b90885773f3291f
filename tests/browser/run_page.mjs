// Opens URL in Debian's Chromium through playwright-core, waits for the page to set window.__result, and prints
// {result, console} as JSON (console: the page's warning/error messages and uncaught exceptions).
// Usage: node run_page.mjs URL [CHROMIUM]   (CHROMIUM defaults to /usr/bin/chromium)
import { mkdtempSync, rmSync } from 'node:fs';
import { createRequire } from 'node:module';
import { tmpdir } from 'node:os';
import path from 'node:path';

const require = createRequire(new URL('../../services/assets/node/package.json', import.meta.url));
const { chromium } = require('playwright-core');

const [url, executablePath = '/usr/bin/chromium'] = process.argv.slice(2);
const userDataDir = mkdtempSync(path.join(tmpdir(), 'p3d-chromium-'));
const context = await chromium.launchPersistentContext(userDataDir, {
  executablePath,
  headless: true,
  args: [
    '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
  ],
});
const messages = [];
try {
  const page = await context.newPage();
  page.on('console', (m) => { if (m.type() === 'error' || m.type() === 'warning') messages.push(`${m.type()}: ${m.text()}`); });
  page.on('pageerror', (e) => messages.push(`pageerror: ${e.message}`));
  await page.goto(url);
  await page.waitForFunction(() => window.__result !== undefined, null, { timeout: 60000 });
  const result = await page.evaluate(() => window.__result);
  process.stdout.write(JSON.stringify({ result, console: messages }));
} finally {
  await context.close();
  rmSync(userDataDir, { recursive: true, force: true });
}
