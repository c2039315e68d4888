//! `lidarspace gateway --config gateway.toml`: runs the real-sensor gateway of the crate
//! `lidarspace-gateway` until SIGTERM.

use std::path::Path;

use lidarspace_gateway::config::GatewayConfig;

/// Runs the gateway of `config` until SIGTERM.
pub async fn run(config: &Path) -> anyhow::Result<()> {
    let config = GatewayConfig::load(config).map_err(anyhow::Error::msg)?;
    lidarspace_gateway::run::run(config)
        .await
        .map_err(anyhow::Error::msg)
}
