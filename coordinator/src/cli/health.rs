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
    /// CA certificate (PEM) to trust for an https:// server.
    #[arg(long, value_name = "FILE.pem")]
    ca: Option<std::path::PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let mut ep = tonic::transport::Endpoint::from_shared(a.coordinator.clone())?
            .connect_timeout(Duration::from_secs(2))
            .timeout(Duration::from_secs(2));
        if a.coordinator.starts_with("https://") {
            let mut tls = tonic::transport::ClientTlsConfig::new().with_enabled_roots();
            if let Some(p) = &a.ca {
                let pem = std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                tls = tls.ca_certificate(tonic::transport::Certificate::from_pem(pem));
            }
            ep = ep.tls_config(tls)?;
        }
        let ch = ep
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
