// Count the messages per topic of an MCAP file with the TypeScript reference reader (@mcap/core).
import { readFileSync } from "node:fs";
import { McapStreamReader } from "@mcap/core";
import zstd from "@foxglove/wasm-zstd";

await zstd.isLoaded;
const reader = new McapStreamReader({
  decompressHandlers: { zstd: (data, size) => zstd.decompress(data, Number(size)) },
});
reader.append(readFileSync(process.argv[2]));
const channels = new Map();
const counts = {};
let footer = false;
for (let rec; (rec = reader.nextRecord()); ) {
  if (rec.type === "Channel") channels.set(rec.id, rec.topic);
  else if (rec.type === "Message") {
    const topic = channels.get(rec.channelId);
    counts[topic] = (counts[topic] ?? 0) + 1;
  } else if (rec.type === "Footer") footer = true;
}
console.log(JSON.stringify({ footer, counts }));
