//! Server targets: `http://host:port` (one connection) or `dns:///host:port` (every address the
//! name resolves to, balanced per request and re-resolved every [`RESOLVE_EVERY`]), the form
//! gRPC clients use for a Kubernetes headless Service.

use std::collections::HashSet;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, bail};
use tonic::transport::channel::Change;
use tonic::transport::{Channel, Endpoint};

/// How often a `dns:///` target is resolved again (pods come and go).
pub const RESOLVE_EVERY: Duration = Duration::from_secs(15);
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// `host:port` of a `dns:///host:port` (or `dns:host:port`) target; `None` for other URLs.
pub fn dns_target(url: &str) -> Option<&str> {
    url.strip_prefix("dns:///")
        .or_else(|| url.strip_prefix("dns:"))
}

fn endpoint(url: String) -> anyhow::Result<Endpoint> {
    Ok(Endpoint::from_shared(url.clone())
        .with_context(|| {
            format!("`{url}` is not a server URL (expected http://host:port or dns:///host:port)")
        })?
        .connect_timeout(CONNECT_TIMEOUT))
}

async fn resolve(host_port: &str) -> anyhow::Result<HashSet<SocketAddr>> {
    let addrs: HashSet<SocketAddr> = tokio::net::lookup_host(host_port)
        .await
        .with_context(|| format!("cannot resolve `{host_port}`"))?
        .collect();
    if addrs.is_empty() {
        bail!("`{host_port}` resolves to no address");
    }
    Ok(addrs)
}

/// A channel to `url`. For `dns:///`, requests are spread over the resolved addresses; a task
/// on the current runtime keeps the set current and ends when the channel is dropped.
pub async fn channel(url: &str) -> anyhow::Result<Channel> {
    let Some(host_port) = dns_target(url) else {
        return endpoint(url.to_string())?
            .connect()
            .await
            .with_context(|| format!("cannot connect to the world-model server at {url}"));
    };
    if !host_port.contains(':') {
        bail!("`{url}`: a dns target needs a port (dns:///host:port)");
    }
    let mut current = resolve(host_port).await?;
    let (channel, tx) = Channel::balance_channel::<SocketAddr>(64);
    for addr in &current {
        tx.send(Change::Insert(*addr, endpoint(format!("http://{addr}"))?))
            .await
            .context("the balancer stopped")?;
    }
    let host_port = host_port.to_string();
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(RESOLVE_EVERY).await;
            if tx.is_closed() {
                return;
            }
            // A failed lookup keeps the last known addresses.
            let Ok(next) = resolve(&host_port).await else {
                continue;
            };
            for gone in current.difference(&next) {
                if tx.send(Change::Remove(*gone)).await.is_err() {
                    return;
                }
            }
            for new in next.difference(&current) {
                let Ok(e) = endpoint(format!("http://{new}")) else {
                    continue;
                };
                if tx.send(Change::Insert(*new, e)).await.is_err() {
                    return;
                }
            }
            current = next;
        }
    });
    Ok(channel)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dns_targets_are_recognised() {
        assert_eq!(dns_target("dns:///wmunit:50051"), Some("wmunit:50051"));
        assert_eq!(dns_target("dns:wmunit:50051"), Some("wmunit:50051"));
        assert_eq!(dns_target("http://wmunit:50051"), None);
    }
}
