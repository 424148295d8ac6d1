// Drives the service's viewer pages in headless Chromium (Debian's /usr/bin/chromium, WebGL on
// SwiftShader) for tests/test_viewer.py, as a person would: signs in through the index page's key
// form when a key is given, opens each page, waits for window.qshapeReady, runs the page's steps
// in order (each one's value is kept), and saves screenshots.  Steps are data, not code (the pages'
// Content-Security-Policy forbids evaluating strings): ["input", SELECTOR, VALUE] moves a control as
// a person would (sets its value, dispatches "input"); [METHOD, ARGS...] calls window.qshapeView.
//
//   node tools/gltf/pages.mjs PLAN.json
//
// PLAN: {"base": URL, "key": KEY|null, "out": DIR, "pages": [{"name", "path", "ready": SELECTOR (default:
//        window.qshapeReady), "steps": [STEP...], "shots": {"file.png": "css selector"}}]}
// prints {"pages": [{name, status, values, console, pageErrors, text}], "requests": [URL...] (asked for),
// "responses": [URL...] (answered; a request the page's policy refused has none)};
// exit 1 on a failure to drive the browser (the error on stderr).
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { watchedPage, withChromium } from './chromium.mjs';

const plan = JSON.parse(readFileSync(process.argv[2], 'utf8'));
const executablePath = plan.chromium || process.env.CHROMIUM || '/usr/bin/chromium';
const timeout = 1000 * (plan.timeout || 120);
await withChromium({ executablePath, timeout, viewport: { width: 1400, height: 1000 } }, async (context) => {
  const requests = [];
  const responses = [];
  context.on('request', (r) => requests.push(r.url()));
  context.on('response', (r) => responses.push(r.url()));
  if (plan.key) {
    const page = await context.newPage();
    await page.goto(`${plan.base}/`, { timeout });
    await page.fill('input[name=key]', plan.key);
    await Promise.all([page.waitForNavigation({ timeout }), page.click('button[type=submit]')]);
    await page.waitForFunction(() => window.qshapeReady === true, null, { timeout });
    await page.close();
  }
  const pages = [];
  for (const spec of plan.pages) {
    const { page, messages, pageErrors } = await watchedPage(context, timeout);
    const response = await page.goto(`${plan.base}${spec.path}`, { waitUntil: 'load', timeout });
    const values = [];
    if (response.status() === 200) {
      if (spec.ready) await page.waitForSelector(spec.ready, { timeout });
      else await page.waitForFunction(() => window.qshapeReady === true || document.querySelector('.error'), null, { timeout });
      for (const [what, ...args] of spec.steps || []) {
        if (what === 'input') {
          values.push(await page.locator(args[0]).first().evaluate((node, value) => {
            node.value = value;
            node.dispatchEvent(new Event('input', { bubbles: true }));
            node.dispatchEvent(new Event('change', { bubbles: true }));
            return node.value;
          }, String(args[1])));
        } else {
          values.push(await page.evaluate(([method, params]) => window.qshapeView[method](...params), [what, args]));
        }
        await page.waitForTimeout(50);
      }
      for (const [file, selector] of Object.entries(spec.shots || {})) {
        await page.locator(selector).first().screenshot({ path: join(plan.out, file) });
      }
    }
    pages.push({ name: spec.name, status: response.status(), values, console: messages, pageErrors,
      text: (await page.textContent('body')) || '' });
    await page.close();
  }
  return { pages, requests, responses };
});
