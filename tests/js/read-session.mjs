// Read a daqd session file with @mcap/core (the reader Foxglove uses) and print a JSON
// summary on stdout for tests/test_session_js.py to compare with the Python reader.
// Usage: node read-session.mjs FILE.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import * as zstd from "@foxglove/wasm-zstd";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read-session.mjs FILE.mcap");
  process.exit(2);
}
await zstd.isLoaded;
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    const { bytesRead } = await handle.read(buf, 0, Number(length), Number(offset));
    if (bytesRead !== Number(length)) throw new Error(`short read at ${offset}`);
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => zstd.decompress(data, Number(size)) },
});

const channels = {};
for (const ch of reader.channelsById.values()) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[ch.topic] = {
    messageEncoding: ch.messageEncoding,
    schemaName: schema?.name,
    schemaEncoding: schema?.encoding,
  };
}
const counts = {};
const raw = [];
let zeroLogTimes = 0;
const decoder = new TextDecoder();
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  counts[topic] = (counts[topic] ?? 0) + 1;
  if (msg.logTime === 0n) zeroLogTimes++;
  if (topic === "/lvdt/raw") {
    const d = JSON.parse(decoder.decode(msg.data));
    raw.push([msg.logTime.toString(), d.seq, ...d.counts]);
  }
}
const metadata = {};
for await (const m of reader.readMetadata()) metadata[m.name] = Object.fromEntries(m.metadata);
const attachments = [];
for await (const a of reader.readAttachments()) attachments.push(a.name);
console.log(JSON.stringify({
  profile: reader.header.profile,
  library: reader.header.library,
  compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
  chunks: reader.chunkIndexes.length,
  messageCount: reader.statistics ? Number(reader.statistics.messageCount) : null,
  channels, counts, raw, zeroLogTimes, metadata, attachments,
}));
await handle.close();
