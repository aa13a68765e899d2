/**
 * A game backend in TypeScript on Node.js. Stride's types are generated from the served
 * /openapi.json by openapi-typescript (`--default-non-nullable false`) into ./stride.d.ts, and
 * every call goes through openapi-fetch. Compiled under strict tsc (tsconfig.json) and run by
 * tests/clients/test_typescript_client.py:
 *
 *   STRIDE_ADMIN_KEY=<admin key> node backend.js <server URL>
 *
 * With the admin key it creates an experiment and mints a client key; with the client key it plays
 * 70 days for two players (next-arm, then the day's steps), reads each player's history page by
 * page to its end and provokes two problem answers. The bodies are plain: every property the
 * server defaults is left out. A 429 or 503 is sent again after its Retry-After. Any unexpected
 * answer throws, so the process exits non-zero; the last line printed is a JSON summary.
 */
import createClient from "openapi-fetch";
import type { components, paths } from "./stride.js";

type Schemas = components["schemas"];
type Problem = Schemas["Problem"];

const DAYS = 70;
const PLAYERS = ["runner-1", "walker-2"] as const;
const START = Date.UTC(2026, 2, 2); // 2026-03-02, on the experiment's virtual calendar
const PAGE_SIZE = 30;
const ARMS: Schemas["Arm"][] = [
  { name: "A", value: -0.2 },
  { name: "B", value: -0.1 },
  { name: "C", value: 0.0 },
];

function fail(message: string): never {
  throw new Error(message);
}

function check(condition: boolean, message: string): asserts condition {
  if (!condition) fail(message);
}

function isoDate(day: number): string {
  return new Date(START + day * 86_400_000).toISOString().slice(0, 10);
}

function stepsOf(player: number, day: number, arm: number): number {
  return 4000 + 900 * arm + 37 * day + 500 * player;
}

function answer<T>(result: { data?: T; error?: unknown; response: Response }, status: number, what: string): T {
  check(result.response.status === status && result.data !== undefined,
    `${what}: expected ${status}, got ${result.response.status} ${JSON.stringify(result.error ?? null)}`);
  return result.data;
}

function problem(result: { error?: Problem; response: Response }, status: number, code: string): Problem {
  const type = result.response.headers.get("content-type") ?? "";
  check(type.startsWith("application/problem+json"), `expected problem+json, got ${type}`);
  const error = result.error ?? fail(`expected a problem ${status}, got ${result.response.status}`);
  check(error.status === status && result.response.status === status && error.code === code,
    `expected ${status} ${code}, got ${result.response.status} ${JSON.stringify(error)}`);
  check(error.type === `urn:stride:problem:${code}` && error.title.length > 0, `problem type: ${error.type}`);
  return error;
}

const baseUrl = process.argv[2] ?? fail("usage: STRIDE_ADMIN_KEY=<key> node backend.js <server URL>");
const adminKey = process.env["STRIDE_ADMIN_KEY"] ?? fail("STRIDE_ADMIN_KEY is not set");

// 429 (rate limited) and 503 (overloaded) are refused before any work: send the request again
// after its Retry-After seconds, as every client of the service should.
const RETRIES = 20;
let retried = 0;

async function retryingFetch(request: Request): Promise<Response> {
  for (let attempt = 0; ; attempt++) {
    const response = await fetch(request.clone());
    if (![429, 503].includes(response.status) || attempt === RETRIES) return response;
    const seconds = Number(response.headers.get("retry-after") ?? "1");
    await response.body?.cancel();
    retried += 1;
    await new Promise((resolve) => setTimeout(resolve, 1000 * Math.min(Number.isFinite(seconds) ? seconds : 1, 5)));
  }
}

function stride(key: string) {
  return createClient<paths>({ baseUrl, fetch: retryingFetch, headers: { Authorization: `Bearer ${key}` } });
}

// --- the admin flow ---------------------------------------------------------------------------
const admin = stride(adminKey);
const experiment = answer(await admin.POST("/experiments", {
  body: {
    name: "typescript-backend",
    arms: ARMS,
    strategy: { kind: "thompson" },
    oracle: { kind: "regression" },
    calendar: "virtual",
  },
}), 201, "create_experiment");
check(experiment.version === 1 && experiment.arms.length === ARMS.length, "the experiment as created");
const ucbt = answer(await admin.POST("/experiments", {
  body: { name: "typescript-ucbt", arms: ARMS, strategy: { kind: "ucbt" }, calendar: "virtual" },
}), 201, "create_experiment (ucbt)");
const minted = answer(await admin.POST("/experiments/{experiment_id}/keys", {
  params: { path: { experiment_id: experiment.id } },
  body: { label: "typescript backend" },
}), 201, "create_key");
check(minted.role === "client" && minted.experiment_id === experiment.id, "the minted key");

// --- 70 days for two players ------------------------------------------------------------------
const game = stride(minted.key);
const posted = new Map<string, Map<number, number>>(PLAYERS.map((p) => [p, new Map()]));
const arms = new Map<string, Record<string, number>>(PLAYERS.map((p) => [p, {}]));
for (let day = 0; day < DAYS; day++) {
  const date = isoDate(day);
  for (const [i, player] of PLAYERS.entries()) {
    const path = { player_id: player };
    const decision = answer(await game.POST("/players/{player_id}/next-arm", { params: { path }, body: { date } }),
      201, `next_arm ${player} ${date}`);
    check(decision.player_id === player && decision.day === day + 1 && decision.date === date
      && decision.config_version === 1, `decision ${JSON.stringify(decision)}`);
    check(decision.propensity > 0 && decision.propensity <= 1, `propensity ${decision.propensity}`);
    check(ARMS[decision.arm.index]?.name === decision.arm.name, `arm ${JSON.stringify(decision.arm)}`);
    const steps = stepsOf(i, decision.day, decision.arm.index);
    const reward = answer(await game.POST("/players/{player_id}/rewards", {
      params: { path },
      body: { decision_id: decision.decision_id, steps },
    }), 201, `post_reward ${player} ${date}`);
    check(reward.status === "stored" && reward.steps === steps, `reward ${JSON.stringify(reward)}`);
    posted.get(player)?.set(decision.day, steps);
    const counts = arms.get(player) ?? fail(player);
    counts[decision.arm.name] = (counts[decision.arm.name] ?? 0) + 1;
  }
}

// --- the history, page by page ----------------------------------------------------------------
const players: Record<string, object> = {};
let lastDecision: Schemas["DecisionOut"] | undefined;
for (const player of PLAYERS) {
  const seen = new Map<number, number>();
  let pages = 0;
  let after: number | null | undefined = 0;
  while (after !== null && after !== undefined) {
    const page: Schemas["HistoryPage"] = answer(await game.GET("/players/{player_id}/history", {
      params: { path: { player_id: player }, query: { after_day: after, limit: PAGE_SIZE } },
    }), 200, `get_history ${player} after ${after}`);
    pages += 1;
    check(page.items.length <= PAGE_SIZE && pages <= DAYS, `page ${pages} of ${player}`);
    for (const item of page.items) {
      check(item.player_id === player && !seen.has(item.day) && item.steps !== null && item.steps !== undefined,
        `history item ${JSON.stringify(item)}`);
      seen.set(item.day, item.steps);
      lastDecision = item;
    }
    after = page.next_after_day;
  }
  const expected = posted.get(player) ?? fail(player);
  check(seen.size === expected.size && [...expected].every(([day, steps]) => seen.get(day) === steps),
    `${player}: the history differs from the rewards posted`);
  const summary = answer(await game.GET("/players/{player_id}", { params: { path: { player_id: player } } }),
    200, `get_player ${player}`);
  players[player] = {
    decisions: summary.decisions,
    rewarded: summary.rewarded,
    latest_day: summary.latest_day,
    history_items: seen.size,
    history_pages: pages,
    steps_total: [...seen.values()].reduce((a, b) => a + b, 0),
    arms: arms.get(player),
  };
}

// --- problem answers ----------------------------------------------------------------------------
const decided = lastDecision ?? fail("no decision in the history");
const target = { params: { path: { player_id: decided.player_id } } };
const invalid = problem(await game.POST("/players/{player_id}/rewards", {
  ...target, body: { decision_id: decided.decision_id, steps: -1 },
}), 422, "validation_error");
const conflict = problem(await game.POST("/players/{player_id}/rewards", {
  ...target, body: { decision_id: decided.decision_id, steps: (decided.steps ?? 0) + 1 },
}), 409, "reward_conflict");

console.log(JSON.stringify({
  experiment_id: experiment.id,
  strategy: experiment.strategy,
  oracle: experiment.oracle,
  forced_pulls: experiment.forced_pulls,
  ucbt_strategy: ucbt.strategy,
  players,
  problems: [
    { status: invalid.status, code: invalid.code, locs: (invalid.errors ?? []).map((issue) => issue.loc) },
    { status: conflict.status, code: conflict.code },
  ],
  retried,
}));
