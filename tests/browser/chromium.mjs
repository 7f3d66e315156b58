// Debian's Chromium through playwright-core, headless, never a downloaded browser.
// CHROMIUM overrides the default /usr/bin/chromium.

import { chromium } from 'playwright-core';
import fs from 'node:fs';

export const CHROMIUM_ARGS = [
  '--headless',
  '--no-sandbox',
  '--disable-gpu',
  '--disable-background-networking',
  '--disable-component-update',
  '--disable-sync',
  '--no-first-run',
];

/** Launches the system Chromium; `fail` reports a missing browser. */
export async function launchChromium(fail) {
  const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
  if (!fs.existsSync(executablePath)) fail(`no Chromium at ${executablePath} (set CHROMIUM)`);
  return chromium.launch({ executablePath, args: CHROMIUM_ARGS });
}
