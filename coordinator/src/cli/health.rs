//! `fetalfarm health`: asks a coordinator's (or a worker's) gRPC health service.

use std::time::Duration;

use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The server to ask.
    #[arg(
        long,
        env = "FETALFARM_COORDINATOR",
        default_value = "http://127.0.0.1:7070"
    )]
    coordinator: String,
    /// The service to ask about (default: the server as a whole).
    #[arg(long, default_value = "")]
    service: String,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let ch = tonic::transport::Endpoint::from_shared(a.coordinator.clone())?
            .connect_timeout(Duration::from_secs(2))
            .timeout(Duration::from_secs(2))
            .connect()
            .await
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.coordinator))?;
        let r = HealthClient::new(ch)
            .check(HealthCheckRequest { service: a.service })
            .await
            .map_err(|s| anyhow::anyhow!("{}", s.message()))?
            .into_inner();
        let st = ServingStatus::try_from(r.status).unwrap_or(ServingStatus::Unknown);
        println!("{}", st.as_str_name());
        anyhow::ensure!(st == ServingStatus::Serving, "not serving");
        Ok(())
    })
}
