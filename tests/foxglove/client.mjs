// The reference Foxglove WebSocket client against a lidarspace room stream.
// Usage: node client.mjs WS_URL TOKEN
// Subscribes to every advertised channel, prints `ready` once subscribed, unsubscribes from the
// first scan channel after its 20th message, and when the server says the session closed prints one
// JSON line: the channels, message counts per topic, the scan count at the unsubscription, the
// people of each /people update as [stamp_sec, stamp_nsec, track_id, x, y], and each /zones update
// (deleted ids; per entity its id, line type, points [x, y], arrow yaw, label and metadata). Prints
// `zones` when the first /zones update has come.
import protocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const [url, token] = process.argv.slice(2);
const { FoxgloveClient } = protocol;
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL], {
  headers: { Authorization: `Bearer ${token}` },
});
const client = new FoxgloveClient({ ws });
const decoder = new TextDecoder();
const channels = new Map();
const bySubscription = new Map();
const counts = {};
const people = [];
const zones = [];
const statuses = [];
let firstScanSubscription = null;
let scansAtUnsubscribe = null;
let serverInfo = null;

client.on("serverInfo", (info) => {
  serverInfo = info;
});
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    channels.set(channel.id, channel);
    const id = client.subscribe(channel.id);
    bySubscription.set(id, channel);
    if (firstScanSubscription === null && channel.topic.startsWith("/scans/")) {
      firstScanSubscription = id;
    }
  }
  console.log("ready");
});
client.on("message", ({ subscriptionId, data }) => {
  const channel = bySubscription.get(subscriptionId);
  const body = JSON.parse(decoder.decode(data));
  counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
  if (channel.topic === "/people") {
    for (const entity of body.entities) {
      const at = entity.cylinders[0].pose.position;
      people.push([entity.timestamp.sec, entity.timestamp.nsec, Number(entity.id.replace("track-", "")), at.x, at.y]);
    }
  }
  if (channel.topic === "/zones") {
    zones.push({
      deleted: body.deletions.map((d) => d.id),
      entities: body.entities.map((e) => ({
        id: e.id,
        type: e.lines[0].type,
        points: e.lines[0].points.map((p) => [p.x, p.y]),
        arrowYaw: e.arrows.map((a) => 2 * Math.atan2(a.pose.orientation.z, a.pose.orientation.w)),
        label: e.texts[0].text,
        metadata: Object.fromEntries(e.metadata.map((m) => [m.key, m.value])),
      })),
    });
    if (zones.length === 1) {
      console.log("zones");
    }
  }
  if (subscriptionId === firstScanSubscription && counts[channel.topic] === 20) {
    client.unsubscribe(subscriptionId);
    scansAtUnsubscribe = 20;
  }
});
client.on("status", (status) => {
  statuses.push(status.message);
  if (/ is closed$/.test(status.message)) {
    console.log(JSON.stringify({
      serverInfo,
      channels: [...channels.values()].map((c) => ({ id: c.id, topic: c.topic, schemaName: c.schemaName, encoding: c.encoding })),
      counts, scansAtUnsubscribe, people, zones, statuses,
    }));
    client.close();
    process.exit(0);
  }
});
client.on("error", (error) => {
  console.error(`client error: ${error}`);
  process.exit(1);
});
client.on("close", () => {
  console.error("the server closed the socket");
  process.exit(1);
});
