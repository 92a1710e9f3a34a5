// Independent check of an MCAP file with the TypeScript reader (@mcap/core, indexed reader).
//
// Usage: node read_mcap.mjs FILE.mcap
// Prints one JSON object: {"file", "message_count", "counts": {topic: n}, "schemas": {topic: name},
// "chunk_count", "log_time_ns": [first, last]} and exits 0; on a file the indexed reader cannot open
// (no summary/index, bad magic, CRC error) it prints {"error": "..."} and exits 1.
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import decompressLz4 from "@foxglove/wasm-lz4";
import zstd from "@foxglove/wasm-zstd";

/** IReadable over a node file handle: random access by byte offset. */
function fileReadable(handle) {
  return {
    async size() {
      return BigInt((await handle.stat()).size);
    },
    async read(offset, size) {
      const buffer = new Uint8Array(Number(size));
      const { bytesRead } = await handle.read(buffer, 0, buffer.length, Number(offset));
      if (bytesRead !== buffer.length) {
        throw new Error(`short read at offset ${offset}: ${bytesRead} of ${size} bytes`);
      }
      return buffer;
    },
  };
}

async function countMessages(path) {
  await decompressLz4.isLoaded;
  await zstd.isLoaded;
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: fileReadable(handle),
      decompressHandlers: {
        lz4: (buffer, decompressedSize) => decompressLz4(buffer, Number(decompressedSize)),   // logs before zstd
        zstd: (buffer, decompressedSize) => zstd.decompress(buffer, Number(decompressedSize)),
      },
    });
    const counts = {};
    const schemas = {};
    for (const channel of reader.channelsById.values()) {
      counts[channel.topic] = 0;
      schemas[channel.topic] = reader.schemasById.get(channel.schemaId)?.name ?? "";
    }
    let total = 0;
    let first = null;
    let last = null;
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const topic = reader.channelsById.get(message.channelId).topic;
      counts[topic] += 1;
      total += 1;
      if (first === null || message.logTime < first) first = message.logTime;
      if (last === null || message.logTime > last) last = message.logTime;
    }
    return {
      file: path,
      message_count: total,
      counts,
      schemas,
      chunk_count: reader.chunkIndexes.length,
      log_time_ns: first === null ? null : [first.toString(), last.toString()],
    };
  } finally {
    await handle.close();
  }
}

const path = process.argv[2];
if (!path) {
  console.log(JSON.stringify({ error: "usage: node read_mcap.mjs FILE.mcap" }));
  process.exit(2);
}
try {
  console.log(JSON.stringify(await countMessages(path)));
} catch (error) {
  console.log(JSON.stringify({ file: path, error: String(error?.message ?? error) }));
  process.exit(1);
}
