//! `vigil demo`: runs vigil's processes end to end and prints a summary. Today the pipeline is
//! the IPC layer alone: an `ipc echo` process subscribes to every signal, an `ipc send` process
//! publishes one example frame on each, and the demo checks that every frame arrived bit for
//! bit and valid. The sidecar, router and recorder join as they are built.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use clap::Args as ClapArgs;
use ipc_schemas::Signal;
use serde_json::{json, Value};

use super::{emit, LiveArgs};
use crate::Failure;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub live: LiveArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn spawn(
    args: &[String],
) -> Result<(Child, std::io::Lines<BufReader<std::process::ChildStdout>>), Failure> {
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| anyhow::anyhow!("child has no stdout"))?;
    Ok((child, BufReader::new(stdout).lines()))
}

fn events(
    lines: &mut impl Iterator<Item = std::io::Result<String>>,
    until: &str,
) -> Result<Vec<Value>, Failure> {
    let mut out = Vec::new();
    for line in lines {
        let v: Value = serde_json::from_str(&line?)?;
        let done = v["event"] == until;
        out.push(v);
        if done {
            break;
        }
    }
    Ok(out)
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let started = Instant::now();
    let live = [
        "--prefix".to_string(),
        a.live.prefix.clone(),
        "--robot".into(),
        a.live.robot.clone(),
        "--source".into(),
        a.live.source.as_str().into(),
    ];
    let n = Signal::ALL.len();
    let model = format!("{:x}", vigil::examples::example_model_id());
    let mut echo_args: Vec<String> = [
        "ipc",
        "echo",
        "--all",
        "--timeout-s",
        "20",
        "--model-id",
        &model,
    ]
    .map(String::from)
    .to_vec();
    echo_args.extend(live.iter().cloned());
    echo_args.extend(["--count".into(), n.to_string()]);
    let (mut echo, mut echo_out) = spawn(&echo_args)?;
    events(&mut echo_out, "ready")?;

    let mut send_args: Vec<String> = ["ipc", "send", "--all"].map(String::from).to_vec();
    send_args.extend(live.iter().cloned());
    let (mut send, mut send_out) = spawn(&send_args)?;
    let sent = events(&mut send_out, "summary")?;
    let received = events(&mut echo_out, "summary")?;
    let send_ok = send.wait()?.success();
    let echo_ok = echo.wait()?.success();

    let key = |v: &Value| {
        (
            v["service"].as_str().unwrap_or("").to_string(),
            v["header_hex"].clone(),
            v["payload_hex"].clone(),
        )
    };
    let sent_frames: BTreeMap<_, _> = sent
        .iter()
        .filter(|v| v["event"] == "frame")
        .map(|v| (key(v).0.clone(), key(v)))
        .collect();
    let mut matched = 0usize;
    let mut valid = 0usize;
    for v in received.iter().filter(|v| v["event"] == "frame") {
        let k = key(v);
        if sent_frames.get(&k.0) == Some(&k) {
            matched += 1;
        }
        if v["valid"] == true {
            valid += 1;
        }
    }
    let ok = send_ok && echo_ok && matched == n && valid == n;
    let summary = json!({
        "pipeline": "ipc round trip (send -> echo)",
        "signals": n,
        "sent": sent_frames.len(),
        "received_bit_exact": matched,
        "received_valid": valid,
        "elapsed_s": started.elapsed().as_secs_f64(),
        "ok": ok,
    });
    if a.json {
        emit(&summary);
    } else {
        println!("vigil demo: {}", summary["pipeline"].as_str().unwrap_or(""));
        println!("  signals            {n}");
        println!("  sent               {}", sent_frames.len());
        println!("  received bit-exact {matched}");
        println!("  received valid     {valid}");
        println!(
            "  elapsed            {:.2} s",
            started.elapsed().as_secs_f64()
        );
        println!("  result             {}", if ok { "OK" } else { "FAILED" });
    }
    if ok {
        Ok(())
    } else {
        Err(anyhow::anyhow!("the round trip lost or changed frames").into())
    }
}
