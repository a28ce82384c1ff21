// The operator console in a real browser (Debian's Chromium, driven by
// playwright-core) against a real `objloc-server --demo` on loopback:
// started by scripts/browser-test.sh, which passes
//   BASE_URL, TOKEN, MAP_FILE (objloc map demo), QUERIES_FILE, SCREENSHOT.
// Checks: every tile is drawn with its glyphs; without a token the operator
// actions and the live view are off; with it a localisation sent to the
// server appears, live, in the list and on the map, a tile is deleted and goes, and a drive
// uploaded through the page (with progress) brings it back. Exits non-zero
// on the first failed check, or on any error the page logs.

import { readFileSync } from "node:fs";
import { chromium } from "playwright-core";

const { BASE_URL, TOKEN, MAP_FILE, QUERIES_FILE, SCREENSHOT } = process.env;
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const TIMEOUT_MS = 15000;

function check(ok, what) {
  if (!ok) throw new Error(`check failed: ${what}`);
  console.log(`ok - ${what}`);
}

async function api(path, init) {
  const r = await fetch(BASE_URL + path, init);
  return { status: r.status, body: await r.json().catch(() => null) };
}

const browser = await chromium.launch({ executablePath: CHROMIUM, args: ["--no-sandbox"] });
const pageErrors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  page.setDefaultTimeout(TIMEOUT_MS);
  page.on("pageerror", (e) => pageErrors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") pageErrors.push(m.text()); });
  const external = [];
  page.on("request", (r) => { if (!r.url().startsWith(BASE_URL)) external.push(r.url()); });

  await page.goto(BASE_URL + "/");
  const tiles = (await api("/v1/tiles")).body.tiles;
  check(tiles.length > 0, `the demo map has tiles (${tiles.length})`);
  // Every tile is in view once the map is fitted: all their content is loaded.
  await page.waitForFunction((n) => document.querySelectorAll("[data-tile].loaded").length === n, tiles.length);
  for (const t of tiles) {
    const glyphs = await page.locator(`[data-tile="${t.key}"] circle`).count();
    check(glyphs > t.keyframes, `tile ${t.key} is drawn with its keyframes and objects (${glyphs} glyphs)`);
  }
  await page.waitForFunction(() => document.getElementById("h-version").textContent !== "…");
  check((await page.textContent("#h-map")).includes(`${tiles.length} tiles`), "health shows the map's tiles");

  // Read-only without a token.
  const victim = tiles[0].key;
  await page.locator(`[data-tile="${victim}"] rect`).click({ position: { x: 4, y: 30 } });
  await page.waitForFunction((k) => document.getElementById("t-key").textContent === k, victim);
  check(await page.locator("#tile-delete").isDisabled(), "delete is off without a token");
  check(await page.locator("#upload-file").isDisabled(), "upload is off without a token");

  // Where vehicles were is theirs: without a token the live view is off
  // (and never asked for: a 401 would show in the page's log).
  check(await page.locator("#recent-hint").isVisible(), "the live view asks for a token");
  check((await api("/v1/recent")).status === 401 && (await api("/v1/trajectory")).status === 401,
    "the server refuses the live view and the trajectory without a token");
  check(await page.locator("path.trajectory").count() === 0, "no trajectory is drawn without a token");

  // With the token: the operator actions and the live view are on.
  await page.fill("#token", TOKEN);
  await page.click("#token-form button");
  await page.waitForFunction(() => !document.getElementById("tile-delete").disabled);
  check(await page.locator("#recent-hint").isHidden(), "the live view is on with the token");
  await page.locator("path.trajectory").first().waitFor({ state: "attached" });
  check(true, "the mapped trajectory is drawn with the token");

  // A localisation sent by a vehicle (HTTP here) appears, live.
  const query = JSON.parse(readFileSync(QUERIES_FILE, "utf8").split("\n")[0]);
  query.request_id = "browser-test-1";
  const answer = await api("/v1/localize", {
    method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(query),
  });
  check(answer.status === 200 && answer.body.status === "localised", "the real demo query localises");
  const row = page.locator('tr[data-localisation="browser-test-1"]');
  await row.waitFor();
  check((await row.getAttribute("class")) === "localised", "its row is marked localised");
  await page.locator('g.loc.localised[data-localisation="browser-test-1"]').waitFor({ state: "attached" });
  check(true, "its pose is drawn on the map");
  // A refused one shows its reason.
  const far = { ...query, lat: query.lat + 0.05, request_id: "browser-test-far" };
  await api("/v1/localize", { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(far) });
  const farRow = page.locator('tr[data-localisation="browser-test-far"]');
  await farRow.waitFor();
  check((await farRow.textContent()).includes("no_map_here"), "a refused localisation shows its reason");

  // Delete the tile; it goes from the page and the server.
  await page.click("#tile-delete");
  await page.waitForFunction((k) => !document.querySelector(`[data-tile="${k}"]`), victim);
  check((await api(`/v1/tiles/${victim}`)).status === 404, `tile ${victim} is deleted on the server`);
  check(await page.locator("[data-tile]").count() === tiles.length - 1, "the other tiles stay");

  // Upload the demo drive through the page: the tile comes back.
  await page.setInputFiles("#upload-file", MAP_FILE);
  await page.waitForFunction(() => /^stored \d+/.test(document.getElementById("upload-state").textContent));
  const state = (await page.textContent("#upload-state")).replace(/, fused \d+$/, "");
  // Exactly the deleted ones are new: the others, uploaded over gRPC by --demo and now as JSON, are the same
  // records (JSON floats parse exactly: serde_json's float_roundtrip).
  const total = tiles.reduce((n, t) => n + t.keyframes, 0);
  check(state === `stored ${tiles[0].keyframes}, unchanged ${total - tiles[0].keyframes}`,
    `the upload stored the deleted keyframes and only those (${state})`);
  check(await page.locator("#upload-progress").evaluate((p) => p.value) === 1, "the progress bar is full");
  await page.waitForFunction((k) => !!document.querySelector(`[data-tile="${k}"].loaded`), victim);
  check(true, `tile ${victim} is drawn again`);
  const view = (await api(`/v1/tiles/${victim}/view`)).body;
  check(view.updated && view.updated.map_version >= 3, `its last update carries the map version (${view.updated?.map_version})`);

  await page.locator(`[data-tile="${victim}"] rect`).click({ position: { x: 4, y: 30 } });
  await page.waitForFunction(() => document.getElementById("t-version").textContent !== "–");
  await page.screenshot({ path: SCREENSHOT });
  check(true, `screenshot saved: ${SCREENSHOT}`);
  check(external.length === 0, `nothing was fetched from outside the server (${external.join(", ")})`);
  check(pageErrors.length === 0, `the page logged no errors (${pageErrors.join(" | ")})`);
} finally {
  await browser.close();
}
