// A Node.js client of recede's agent server, using the standard gRPC packages for Node.
//
//   node cartpole.js [HOST:PORT]      (default 127.0.0.1:50051; start it with `recede serve`)
//
// Creates a cartpole agent, sets a state, runs planner iterations and prints the action as JSON.
"use strict";

const path = require("path");
const grpc = require("@grpc/grpc-js");
const protoLoader = require("@grpc/proto-loader");

const address = process.argv[2] || "127.0.0.1:50051";
const protoRoot = path.resolve(__dirname, "../../proto");
const definition = protoLoader.loadSync("recede/v1/agent.proto", {
  includeDirs: [protoRoot],
  keepCase: true,
  longs: Number,
  defaults: true,
  oneofs: true,
});
const recede = grpc.loadPackageDefinition(definition).recede.v1;
const client = new recede.Agent(address, grpc.credentials.createInsecure());

// Each call gets a deadline, as every gRPC client should.
function call(method, request) {
  return new Promise((resolve, reject) => {
    const deadline = new Date(Date.now() + 30000);
    client[method](request, { deadline }, (error, response) =>
      error ? reject(error) : resolve(response));
  });
}

async function main() {
  const created = await call("CreateAgent", { task_id: "cartpole", seed: 1 });
  const agent_id = created.agent_id;
  try {
    await call("SetState", { agent_id, state: { time: 0, qpos: [0.0, 3.0], qvel: [0.0, 0.0] } });
    const step = await call("PlannerStep", { agent_id, iterations: 5 });
    const { action } = await call("GetAction", { agent_id });
    console.log(JSON.stringify({
      agent_id,
      iterations: step.stats.iterations,
      best_return: step.stats.best_return,
      action,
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
