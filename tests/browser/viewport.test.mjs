// The console on a city-sized map (issue 25): Debian's Chromium against a
// real objloc-server whose store `objloc bench-city` filled (thousands of
// tiles), started by scripts/browser-test.sh with BASE_URL, SCREENSHOT.
// Checks: every tile is listed (outlines) but content is loaded only for the
// tiles in view, at most 600; zooming in and panning far away loads the
// tiles that come into view and drops those that left. Exits non-zero on
// the first failed check or any error the page logs.

import { chromium } from "playwright-core";

const { BASE_URL, SCREENSHOT, MIN_TILES } = process.env;
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const MAX_DRAWN = 600;

function check(ok, what) {
  if (!ok) throw new Error(`check failed: ${what}`);
  console.log(`ok - ${what}`);
}

const browser = await chromium.launch({ executablePath: CHROMIUM, args: ["--no-sandbox"] });
const pageErrors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  page.setDefaultTimeout(30000);
  page.on("pageerror", (e) => pageErrors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") pageErrors.push(m.text()); });
  const tiles = (await (await fetch(BASE_URL + "/v1/tiles")).json()).tiles;
  check(tiles.length >= Number(MIN_TILES || 5000), `the city map has ${tiles.length} tiles`);
  await page.goto(BASE_URL + "/");
  await page.waitForFunction((n) => document.querySelectorAll("[data-tile]").length === n, tiles.length);
  check(true, "every tile is outlined");
  const loaded = () => page.evaluate(() => [...document.querySelectorAll("[data-tile].loaded")].map((g) => g.dataset.tile));
  await page.waitForFunction((m) => document.querySelectorAll("[data-tile].loaded").length === m, MAX_DRAWN);
  check(true, `fitted to the whole city, the ${MAX_DRAWN} tiles nearest the centre have content, no more`);
  check((await page.textContent("#map-note")).includes("zoom in"), "the note says to zoom in for the rest");

  // Zoom in around the map's centre until fewer than 600 tiles are in view.
  const box = await page.locator("#map").boundingBox();
  await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
  for (let i = 0; i < 12; i++) await page.mouse.wheel(0, -100);
  await page.waitForFunction(() => /in view, drawn$/.test(document.getElementById("map-note").textContent));
  const near = await loaded();
  check(near.length > 0 && near.length < MAX_DRAWN, `zoomed in: the ${near.length} tiles in view have content`);

  // Pan to the farthest tile of the list (drag by drag, as an operator
  // does): what comes into view loads, what left is dropped.
  const target = tiles[tiles.length - 1].key;
  check(!near.includes(target), `${target} has no content before`);
  const [mx, my] = [box.x + box.width / 2, box.y + box.height / 2];
  for (let i = 0; i < 200; i++) {
    // The page redraws a tile as its content arrives (a new element), so
    // the one measured may have just left the document: measure again.
    const r = await page.locator(`[data-tile="${target}"] rect`).boundingBox();
    if (!r) { await page.waitForTimeout(50); continue; }
    const [dx, dy] = [mx - (r.x + r.width / 2), my - (r.y + r.height / 2)];
    if (Math.abs(dx) < 40 && Math.abs(dy) < 40) break;
    const clamp = (v, m) => Math.max(-m, Math.min(m, v));
    await page.mouse.move(mx, my);
    await page.mouse.down();
    await page.mouse.move(mx + clamp(dx, 600), my + clamp(dy, 400), { steps: 4 });
    await page.mouse.up();
  }
  await page.waitForFunction((k) => !!document.querySelector(`[data-tile="${k}"].loaded`), target);
  const far = await loaded();
  check(far.includes(target) && far.length < MAX_DRAWN, `panned there: ${target} and the ${far.length - 1} others in view loaded`);
  check(far.every((k) => !near.includes(k)), "the tiles of the first view were dropped");
  const glyphs = await page.locator("[data-tile].loaded circle").count();
  check(glyphs > far.length, `their landmarks are drawn (${glyphs} glyphs)`);
  await page.screenshot({ path: SCREENSHOT });
  check(pageErrors.length === 0, `the page logged no errors (${pageErrors.join(" | ")})`);
} finally {
  await browser.close();
}
