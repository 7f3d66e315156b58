// Shared by the browser scripts: failing with a message, reading the environment, and Debian's
// Chromium through playwright-core, headless, never a downloaded browser (CHROMIUM overrides
// the default /usr/bin/chromium).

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

/** A check that did not hold: reported by its message alone. */
export class Failure extends Error {}

export function fail(msg) {
  throw new Failure(msg);
}

/** The environment variable `name`; without `fallback` it is required. */
export function env(name, fallback) {
  const v = process.env[name];
  if (v === undefined || v === '') {
    if (fallback === undefined) fail(`the environment variable ${name} is required`);
    return fallback;
  }
  return v;
}

/** Launches the system Chromium. */
export async function launchChromium() {
  const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
  if (!fs.existsSync(executablePath)) fail(`no Chromium at ${executablePath} (set CHROMIUM)`);
  return chromium.launch({ executablePath, args: CHROMIUM_ARGS });
}
