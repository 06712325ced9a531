// A Node.js client of recede's agent server, using the standard gRPC packages for Node.
//
//   node cartpole.js [HOST:PORT]      (default 127.0.0.1:50051; start it with `recede serve`)
//
// For a server with a token and TLS (`recede serve --token-file FILE --tls-cert ...`):
//   RECEDE_TOKEN=... RECEDE_TLS_CA=ca.pem node cartpole.js localhost:50051
// RECEDE_TOKEN (or RECEDE_TOKEN_FILE) is sent as "authorization: Bearer <token>" on every call;
// RECEDE_TLS_CA turns TLS on and trusts that CA (PEM); RECEDE_TLS_CLIENT_CERT and
// RECEDE_TLS_CLIENT_KEY present a client certificate to a server with --tls-client-ca.
//
// Creates a cartpole agent, sets a state, runs planner iterations and prints the action as JSON:
// once as GetAction returns it, once evaluated here from GetPolicy (the plan itself, so a plant
// needs no round trip per physics step), and once from SetState with return_action (state to
// action in one call).
"use strict";

const fs = require("fs");
const path = require("path");
const grpc = require("@grpc/grpc-js");
const protoLoader = require("@grpc/proto-loader");

const address = process.argv[2] || "127.0.0.1:50051";
const protoRoot = path.resolve(__dirname, "../../proto");
const definition = protoLoader.loadSync("recede/v1/agent.proto", {
  includeDirs: [protoRoot],
  keepCase: true,
  longs: Number,
  enums: String,
  defaults: true,
  oneofs: true,
});
const recede = grpc.loadPackageDefinition(definition).recede.v1;
const env = process.env;
const read = (file) => (file ? fs.readFileSync(file) : null);
const token = (env.RECEDE_TOKEN || (env.RECEDE_TOKEN_FILE
  ? fs.readFileSync(env.RECEDE_TOKEN_FILE, "utf8") : "")).trim();
const credentials = env.RECEDE_TLS_CA || env.RECEDE_TLS_CLIENT_CERT
  ? grpc.credentials.createSsl(read(env.RECEDE_TLS_CA), read(env.RECEDE_TLS_CLIENT_KEY),
    read(env.RECEDE_TLS_CLIENT_CERT))
  : grpc.credentials.createInsecure();
const client = new recede.Agent(address, credentials);
// The token goes as call metadata rather than call credentials: grpc-js sends those over TLS
// only, and a token over plaintext loopback is fine (the server refuses it beyond loopback).
const metadata = new grpc.Metadata();
if (token) metadata.set("authorization", `Bearer ${token}`);

// Each call gets a deadline, as every gRPC client should.
function call(method, request) {
  return new Promise((resolve, reject) => {
    const deadline = new Date(Date.now() + 30000);
    client[method](request, metadata, { deadline }, (error, response) =>
      error ? reject(error) : resolve(response));
  });
}

// A Tensor message as rows: shape [] or [n] gives a flat array, [S, nu] an array of S rows.
function rows(tensor) {
  const { data, shape } = tensor;
  if (shape.length < 2) return data;
  const width = shape[1];
  return Array.from({ length: shape[0] }, (_, i) => data.slice(i * width, (i + 1) * width));
}

// A SPLINE policy's action at `time`, as recede.protocol.policy.SplinePolicy (and MJPC's
// TimeSpline): constant before the first node and after the last; cubic slopes are finite
// differences, one-sided at the ends and the mean of the two neighbouring slopes inside; the
// result is clamped to the control range. (FEEDBACK policies, iLQG's, add gains times the state
// difference: see proto/recede/v1/agent.proto.)
function splineAction(policy, time) {
  if (policy.kind !== "SPLINE") throw new Error(`policy kind ${policy.kind}: not a spline`);
  const t = policy.node_times.data, p = rows(policy.node_values);
  const lower = policy.ctrl_lower.data, upper = policy.ctrl_upper.data;
  const nu = lower.length, S = t.length;
  const clamp = (u) => u.map((v, j) => Math.min(Math.max(v, lower[j]), upper[j]));
  if (S === 0) return clamp(new Array(nu).fill(0));
  if (S === 1) return clamp(p[0]);
  let i = 0;  // the last node at or before `time` (bisect right, minus one)
  while (i + 1 < S && t[i + 1] <= time) i++;
  if (policy.interpolation === "ZERO") return clamp(p[i]);
  i = Math.min(i, S - 2);
  const span = t[i + 1] - t[i];
  const s = Math.min(Math.max((time - t[i]) / span, 0), 1);
  if (policy.interpolation === "LINEAR") return clamp(p[i].map((a, j) => (1 - s) * a + s * p[i + 1][j]));
  const slope = (k, j) => {
    const g = (a) => (p[a + 1][j] - p[a][j]) / (t[a + 1] - t[a]);
    return k === 0 ? g(0) : k === S - 1 ? g(S - 2) : 0.5 * (g(k - 1) + g(k));
  };
  const s2 = s * s, s3 = s2 * s;
  return clamp(p[i].map((a, j) => (2 * s3 - 3 * s2 + 1) * a + (s3 - 2 * s2 + s) * span * slope(i, j)
    + (-2 * s3 + 3 * s2) * p[i + 1][j] + (s3 - s2) * span * slope(i + 1, j)));
}

async function main() {
  const created = await call("CreateAgent", { task_id: "cartpole", seed: 1 });
  const agent_id = created.agent_id;
  try {
    await call("SetState", { agent_id, state: { time: 0, qpos: [0.0, 3.0], qvel: [0.0, 0.0] } });
    const step = await call("PlannerStep", { agent_id, iterations: 5 });
    const { action } = await call("GetAction", { agent_id });
    const later = 0.137;  // s, between the plan's nodes
    const { action: action_later } = await call("GetAction", { agent_id, time: later });
    const { policy } = await call("GetPolicy", { agent_id });
    const oneCall = await call("SetState", {
      agent_id, state: { time: 0, qpos: [0.0, 3.0], qvel: [0.0, 0.0] }, return_action: true });
    console.log(JSON.stringify({
      agent_id,
      iterations: step.stats.iterations,
      best_return: step.stats.best_return,
      action,
      policy_iteration: policy.iteration,
      policy_action: splineAction(policy, 0),
      action_later,
      policy_action_later: splineAction(policy, later),
      set_state_action: oneCall.action,
    }));
  } finally {
    await call("CloseAgent", { agent_id });
    client.close();
  }
}

main().catch((error) => {
  console.error(`recede node example: ${error.code ? `code ${error.code}: ` : ""}${error.message}`);
  process.exit(1);
});
