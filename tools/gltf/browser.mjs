// Opens pages in headless Chromium (Debian's /usr/bin/chromium, WebGL on SwiftShader), one after
// the other in one browser, and prints what each page's `window.qshapeResult` (a promise)
// resolves to, as one JSON document:
//
//   node tools/gltf/browser.mjs URL... [--timeout SECONDS] [--chromium PATH]
//
// {"pages": [{url, result, console: [{type, text}], pageErrors: [...]}, ...]}; exit 1 (the error
// on stderr) when a page's promise rejects or the browser cannot start, 2 on bad usage.  Used by
// tests/test_browser_decoder.py with tools/gltf/readback.html.  No browser is downloaded: the
// executable is given (default /usr/bin/chromium, or $CHROMIUM).
import { mkdtemp, rm } from 'node:fs/promises';
import { tmpdir } from 'node:os';
import { join } from 'node:path';
import { chromium } from 'playwright-core';

const args = process.argv.slice(2);
const option = (name, fallback) => {
  const i = args.indexOf(name);
  if (i < 0) return fallback;
  const [, value] = args.splice(i, 2);
  return value;
};
const timeout = 1000 * Number(option('--timeout', '120'));
const executablePath = option('--chromium', process.env.CHROMIUM || '/usr/bin/chromium');
if (args.length === 0) {
  console.error('usage: node browser.mjs URL... [--timeout SECONDS] [--chromium PATH]');
  process.exit(2);
}

const FLAGS = [
  '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader', // WebGL2 on the CPU
];

const profile = await mkdtemp(join(tmpdir(), 'qshape-chromium-'));
let context = null;
let status = 0;
try {
  context = await chromium.launchPersistentContext(profile, { executablePath, headless: true, args: FLAGS, timeout });
  const pages = [];
  for (const url of args) {
    const page = await context.newPage();
    const messages = [];
    const pageErrors = [];
    page.on('console', (m) => messages.push({ type: m.type(), text: m.text() }));
    page.on('pageerror', (e) => pageErrors.push(String(e && e.stack ? e.stack : e)));
    page.setDefaultTimeout(timeout);
    await page.goto(url, { waitUntil: 'load', timeout });
    await page.waitForFunction(() => window.qshapeResult !== undefined, null, { timeout });
    let result;
    try {
      result = await page.evaluate(() => window.qshapeResult);
    } catch (err) {
      throw new Error(`${url}: ${err.message}\nconsole: ${JSON.stringify(messages)}\npage errors: ${JSON.stringify(pageErrors)}`);
    }
    pages.push({ url, result, console: messages, pageErrors });
    await page.close();
  }
  process.stdout.write(JSON.stringify({ pages }) + '\n');
} catch (err) {
  console.error(String(err && err.stack ? err.stack : err));
  status = 1;
} finally {
  if (context) await context.close().catch(() => {});
  await rm(profile, { recursive: true, force: true }).catch(() => {});
}
process.exit(status);
