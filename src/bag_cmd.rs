//! `pipeline bag`: look inside a recording before writing its topic map,
//! and dump decoded messages (natively or through rosbags) to compare.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::{Subcommand, ValueEnum};
use recordings::decoder::Decoder;

#[derive(Subcommand)]
pub enum BagCmd {
    /// Container, topics (type, encoding, count, definition present) and metadata.
    Info { path: PathBuf },
    /// Decoded messages as canonical JSON lines: topic, log time, value.
    Dump {
        path: PathBuf,
        /// Only this topic (repeatable; default: all).
        #[arg(long)]
        topic: Vec<String>,
        /// At most this many messages.
        #[arg(long)]
        limit: Option<usize>,
        /// Decoder: the native one, or the rosbags library through pyo3.
        #[arg(long, value_enum, default_value_t = Via::Native)]
        via: Via,
        /// Print only the number of messages decoded (for benchmarks).
        #[arg(long)]
        count_only: bool,
    },
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum Via {
    Native,
    Rosbags,
}

pub fn run(cmd: &BagCmd) -> Result<ExitCode> {
    match cmd {
        BagCmd::Info { path } => {
            let bag = recordings::open_bag(path)?;
            println!("{}: {}", path.display(), bag.format());
            for f in bag.files() {
                println!("  file {}", f.display());
            }
            for c in bag.connections() {
                println!(
                    "  {} {} [{:?}] {} messages{}",
                    c.topic,
                    c.msgtype,
                    c.encoding,
                    c.count.map_or("?".to_string(), |n| n.to_string()),
                    if c.definition.is_some() {
                        ""
                    } else {
                        " (no definition in the recording)"
                    }
                );
            }
            for (k, v) in bag.metadata() {
                println!("  metadata {k} = {v}");
            }
            Ok(ExitCode::SUCCESS)
        }
        BagCmd::Dump {
            path,
            topic,
            limit,
            via,
            count_only,
        } => {
            let limit = limit.unwrap_or(usize::MAX);
            let (via, count_only) = (*via, *count_only);
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            let mut n = 0usize;
            match via {
                Via::Native => {
                    let bag = recordings::open_bag(path)?;
                    let conns: Vec<&recordings::Connection> = bag
                        .connections()
                        .iter()
                        .filter(|c| topic.is_empty() || topic.contains(&c.topic))
                        .collect();
                    let decoders = conns
                        .iter()
                        .map(|c| Ok((c.id, (c.topic.clone(), Decoder::new(c, path, None)?))))
                        .collect::<Result<std::collections::BTreeMap<_, _>>>()?;
                    let ids: Vec<u32> = decoders.keys().copied().collect();
                    if ids.is_empty() {
                        bail!("{}: no topic matches {topic:?}", path.display());
                    }
                    for msg in bag.messages(&ids)? {
                        if n >= limit {
                            break;
                        }
                        let msg = msg?;
                        let (name, dec) = &decoders[&msg.conn];
                        let v = dec.decode(&msg)?;
                        if !count_only {
                            writeln!(
                                out,
                                "{{\"topic\":{},\"log_time\":{},\"value\":{}}}",
                                serde_json::to_string(name)?,
                                msg.log_time,
                                v.to_canonical_json()
                            )?;
                        }
                        n += 1;
                    }
                }
                Via::Rosbags => {
                    for (name, log_time, json) in rosbags_decode(path)? {
                        if n >= limit {
                            break;
                        }
                        if !topic.is_empty() && !topic.contains(&name) {
                            continue;
                        }
                        if !count_only {
                            writeln!(
                                out,
                                "{{\"topic\":{},\"log_time\":{log_time},\"value\":{json}}}",
                                serde_json::to_string(&name)?
                            )?;
                        }
                        n += 1;
                    }
                }
            }
            if count_only {
                writeln!(out, "{n}")?;
            }
            out.flush()?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

#[cfg(feature = "python")]
fn rosbags_decode(path: &std::path::Path) -> Result<Vec<(String, u64, String)>> {
    Ok(recordings::python::rosbags_decode_all(path)?)
}

#[cfg(not(feature = "python"))]
fn rosbags_decode(_: &std::path::Path) -> Result<Vec<(String, u64, String)>> {
    bail!("--via rosbags needs a build with the `python` feature")
}
