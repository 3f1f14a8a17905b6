//! `mcl-dlf router --listen tcp/0.0.0.0:7447 [--connect ENDPOINT]`: a zenoh router for a fleet that spans
//! hosts. It is zenoh's own router (a session in router mode, the code `zenohd` runs without its plugins):
//! robots and daemons connect to it, and it routes each publication only to the sessions that subscribe to it.
//! It runs until SIGINT or SIGTERM. Argument handling only.

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::service::fleet::config::{ZenohMode, check_endpoint};
use mcl_dlf::service::fleet::session::zenoh_config;
use zenoh::Wait;

/// Arguments of `router`.
#[derive(Args, Debug)]
pub struct RouterArgs {
    /// Endpoints to listen on (repeat for several).
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/0.0.0.0:7447")]
    pub listen: Vec<String>,
    /// Other routers to connect to (a redundant pair, an area router's core), repeat for several.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
}

/// Runs the router until SIGINT or SIGTERM.
pub fn run(args: RouterArgs) -> Result<()> {
    for e in args.listen.iter().chain(&args.connect) {
        check_endpoint(e).map_err(|r| anyhow::anyhow!("{r}"))?;
    }
    let c = zenoh_config(ZenohMode::Router, &args.listen, &args.connect, false)?;
    let session = zenoh::open(c)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the zenoh router on {:?}: {e}", args.listen))?;
    tracing::info!(
        "zenoh router {} listening on {:?}, connected to {:?}",
        session.zid(),
        args.listen,
        args.connect
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("the signal runtime")?;
    rt.block_on(async {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r.context("SIGINT handler"),
            _ = term.recv() => Ok(()),
        }
    })?;
    tracing::info!("zenoh router stopping");
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    Ok(())
}
