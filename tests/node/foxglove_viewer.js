// A viewer nobody here wrote: @foxglove/ws-protocol's FoxgloveClient over the `ws` package, offering
// FoxgloveClient.SUPPORTED_SUBPROTOCOL (foxglove.websocket.v1) as Lichtblick and most clients do.
// Usage: node foxglove_viewer.js URL TOPIC...  Subscribes to every advertised channel; prints one JSON
// line {"subscribed": [...topics]} once subscribed to all TOPICs, then, when every TOPIC has had a
// message, one JSON line {"subprotocol", "server", "messages": {topic: n}, "first": {topic: payload}}
// (each topic's first message, parsed from its JSON encoding) and exits 0. Exits 1 on error or after 60 s.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, ...topics] = process.argv.slice(2);
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const topicOf = new Map(); // subscription id -> topic
const subscribed = new Set();
const messages = {};
const first = {};
let server = null;
let announced = false;
let done = false;
const decoder = new TextDecoder();

function fail(why) {
  process.stderr.write(`foxglove_viewer: ${why}\n`);
  process.exit(1);
}
setTimeout(() => fail(`timed out; messages so far ${JSON.stringify(messages)}`), 60000);

client.on("error", (err) => fail(`error: ${err && err.message ? err.message : err}`));
client.on("close", (ev) => (done ? process.exit(0) : fail(`closed: ${ev && ev.code}`)));
client.on("serverInfo", (info) => { server = info.name; });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    if (ch.encoding !== "json") fail(`channel ${ch.topic} is ${ch.encoding}, not json`);
    topicOf.set(client.subscribe(ch.id), ch.topic);
    subscribed.add(ch.topic);
  }
  if (!announced && topics.every((t) => subscribed.has(t))) {
    announced = true;
    process.stdout.write(JSON.stringify({ subscribed: [...subscribed].sort() }) + "\n");
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const topic = topicOf.get(subscriptionId);
  messages[topic] = (messages[topic] || 0) + 1;
  if (!(topic in first)) {
    first[topic] = JSON.parse(decoder.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength)));
  }
  if (!done && topics.every((t) => t in first)) {
    done = true;
    process.stdout.write(JSON.stringify({ subprotocol: ws.protocol, server, messages, first }) + "\n", () => {
      client.close(); // a clean close handshake; "close" then exits 0
    });
  }
});
