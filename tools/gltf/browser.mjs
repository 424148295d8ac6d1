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
import { watchedPage, withChromium } from './chromium.mjs';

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

await withChromium({ executablePath, timeout }, async (context) => {
  const pages = [];
  for (const url of args) {
    const { page, messages, pageErrors } = await watchedPage(context, timeout);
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
  return { pages };
});
