//! Server targets: `http://host:port` (one connection) or `dns:///host:port` (every address the
//! name resolves to, balanced per request and re-resolved every [`RESOLVE_EVERY`]), the form
//! gRPC clients use for a Kubernetes headless Service. `https://host:port` (and `dns:///` with a
//! CA) connect over TLS, verifying the certificate as `host` ([`crate::connect`]).

use std::collections::HashSet;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, bail};
use tonic::transport::channel::Change;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

use crate::connect::Connect;

/// How often a `dns:///` target is resolved again (pods come and go).
pub const RESOLVE_EVERY: Duration = Duration::from_secs(15);
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// `host:port` of a `dns:///host:port` (or `dns:host:port`) target; `None` for other URLs.
pub fn dns_target(url: &str) -> Option<&str> {
    url.strip_prefix("dns:///")
        .or_else(|| url.strip_prefix("dns:"))
}

/// The host of `scheme://[user@]host:port/…`, a `dns:` target or `host:port` (brackets of an
/// IPv6 literal kept off).
fn host_of(url: &str) -> &str {
    let rest = dns_target(url)
        .or_else(|| url.split_once("://").map(|(_, r)| r))
        .unwrap_or(url);
    let authority = rest.split('/').next().unwrap_or(rest);
    let authority = authority.rsplit_once('@').map_or(authority, |(_, h)| h);
    if let Some(v6) = authority.strip_prefix('[') {
        return v6.split(']').next().unwrap_or(v6);
    }
    authority.rsplit_once(':').map_or(authority, |(h, _)| h)
}

fn endpoint(url: String, tls: Option<&ClientTlsConfig>) -> anyhow::Result<Endpoint> {
    let e = Endpoint::from_shared(url.clone())
        .with_context(|| {
            format!(
                "`{url}` is not a server URL (expected http://host:port, https://host:port or \
                 dns:///host:port)"
            )
        })?
        .connect_timeout(CONNECT_TIMEOUT);
    match tls {
        Some(t) => e
            .tls_config(t.clone())
            .with_context(|| format!("`{url}`: the TLS settings")),
        None => Ok(e),
    }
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
pub async fn channel(url: &str, connect: &Connect) -> anyhow::Result<Channel> {
    let tls = connect.tls_for(url, host_of(url))?;
    let Some(host_port) = dns_target(url) else {
        return endpoint(url.to_string(), tls.as_ref())?
            .connect()
            .await
            .with_context(|| format!("cannot connect to the world-model server at {url}"));
    };
    let scheme = if tls.is_some() { "https" } else { "http" };
    if !host_port.contains(':') {
        bail!("`{url}`: a dns target needs a port (dns:///host:port)");
    }
    let mut current = resolve(host_port).await?;
    let (channel, tx) = Channel::balance_channel::<SocketAddr>(64);
    for addr in &current {
        tx.send(Change::Insert(
            *addr,
            endpoint(format!("{scheme}://{addr}"), tls.as_ref())?,
        ))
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
                let Ok(e) = endpoint(format!("{scheme}://{new}"), tls.as_ref()) else {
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

    #[test]
    fn hosts_are_read_off_urls() {
        assert_eq!(host_of("https://wm.example:443"), "wm.example");
        assert_eq!(host_of("dns:///wmunit.ns.svc:50051"), "wmunit.ns.svc");
        assert_eq!(host_of("https://[::1]:50051"), "::1");
        assert_eq!(host_of("https://localhost"), "localhost");
        assert_eq!(host_of("dns:wmunit:50051"), "wmunit");
        assert_eq!(host_of("https://user@wm.example:443/x"), "wm.example");
    }
}
