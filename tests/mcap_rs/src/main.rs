//! Cross-check of an MCAP file with Foxglove's Rust reader, independent of the Python `mcap` package.
//!
//! Usage: `swarm-mcap-check FILE.mcap`. Prints one JSON object on stdout:
//! `{"footer": bool, "counts": {topic: n}, "indexed_counts": {topic: n}, "chunks": n,
//!   "chunk_indexes": n, "schemas": {topic: {"name", "encoding"}}, "message_encodings": {topic: enc}}`.
//! `counts` come from a linear read of every record; `indexed_counts` from reading each chunk
//! through the summary's chunk indexes, so the two agree only if the indexes are complete.
//! Exits 1 with a message on stderr when the file cannot be read.

use std::collections::BTreeMap;
use std::process::ExitCode;

use mcap::records::Record;
use serde_json::{json, Value};

fn check(path: &str) -> Result<Value, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).map_err(|e| format!("{path}: {e}"))? {
        let message = message.map_err(|e| format!("{path}: {e}"))?;
        *counts.entry(message.channel.topic.clone()).or_default() += 1;
    }

    let mut chunks = 0u64;
    let mut footer = false;
    for record in mcap::read::LinearReader::new(&bytes).map_err(|e| format!("{path}: {e}"))? {
        match record.map_err(|e| format!("{path}: {e}"))? {
            Record::Chunk { .. } => chunks += 1,
            Record::Footer(_) => footer = true,
            _ => {}
        }
    }

    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| format!("{path}: summary: {e}"))?
        .ok_or_else(|| format!("{path}: no summary section"))?;
    let mut indexed_counts: BTreeMap<String, u64> = BTreeMap::new();
    for index in &summary.chunk_indexes {
        for message in summary.stream_chunk(&bytes, index).map_err(|e| format!("{path}: chunk: {e}"))? {
            let message = message.map_err(|e| format!("{path}: chunk: {e}"))?;
            *indexed_counts.entry(message.channel.topic.clone()).or_default() += 1;
        }
    }

    let mut schemas = serde_json::Map::new();
    let mut encodings = serde_json::Map::new();
    for channel in summary.channels.values() {
        encodings.insert(channel.topic.clone(), json!(channel.message_encoding));
        let schema = match &channel.schema {
            Some(s) => json!({"name": s.name, "encoding": s.encoding}),
            None => Value::Null,
        };
        schemas.insert(channel.topic.clone(), schema);
    }

    Ok(json!({
        "footer": footer,
        "counts": counts,
        "indexed_counts": indexed_counts,
        "chunks": chunks,
        "chunk_indexes": summary.chunk_indexes.len(),
        "schemas": schemas,
        "message_encodings": encodings,
    }))
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 2 {
        eprintln!("usage: swarm-mcap-check FILE.mcap");
        return ExitCode::from(2);
    }
    match check(&args[1]) {
        Ok(report) => {
            println!("{report}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("swarm-mcap-check: {e}");
            ExitCode::FAILURE
        }
    }
}
