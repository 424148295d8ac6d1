// Debian's headless Chromium (WebGL2 on SwiftShader, on the CPU) through playwright-core, for the
// browser tests: browser.mjs (GPU readback of basis.quaternion.glb) and pages.mjs (the viewer).
// No browser is downloaded: the executable is given (default /usr/bin/chromium, or $CHROMIUM).
import { mkdtemp, rm } from 'node:fs/promises';
import { tmpdir } from 'node:os';
import { join } from 'node:path';
import { chromium } from 'playwright-core';

export const FLAGS = [
  '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader', // WebGL2 on the CPU
];

/**
 * Runs ``work(context)`` in a browser with a throwaway profile and prints what it returns as one
 * JSON document; exits 0, or 1 with the error on stderr.
 */
export async function withChromium({ executablePath, timeout, viewport }, work) {
  const profile = await mkdtemp(join(tmpdir(), 'qshape-chromium-'));
  let context = null;
  let status = 0;
  try {
    context = await chromium.launchPersistentContext(profile, { executablePath, headless: true, args: FLAGS, timeout, viewport });
    process.stdout.write(JSON.stringify(await work(context)) + '\n');
  } catch (err) {
    console.error(String(err && err.stack ? err.stack : err));
    status = 1;
  } finally {
    if (context) await context.close().catch(() => {});
    await rm(profile, { recursive: true, force: true }).catch(() => {});
  }
  process.exit(status);
}

/** A new page whose console messages and uncaught errors are collected as they come. */
export async function watchedPage(context, timeout) {
  const page = await context.newPage();
  const messages = [];
  const pageErrors = [];
  page.on('console', (m) => messages.push({ type: m.type(), text: m.text() }));
  page.on('pageerror', (e) => pageErrors.push(String(e && e.stack ? e.stack : e)));
  page.setDefaultTimeout(timeout);
  return { page, messages, pageErrors };
}
