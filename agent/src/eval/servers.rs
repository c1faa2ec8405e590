//! The servers a job runs on: local ones this process starts (one per core by default), or the
//! addresses given, each name resolved to every server behind it (a Kubernetes headless
//! Service); and the client settings every worker uses.

use super::part::ServerFailure;
use std::net::ToSocketAddrs;
use tissue_scan_client::{ClientOptions, LocalServer, LocalServerOptions};

/// Starts `n` local servers (each dies with this process); their addresses.
pub fn start_local_servers(n: usize) -> Result<(Vec<LocalServer>, Vec<String>), tissue_scan_client::ClientError> {
    let servers = (0..n.max(1))
        .map(|_| LocalServer::start_with(LocalServerOptions { die_with_parent: true, ..LocalServerOptions::default() }))
        .collect::<Result<Vec<_>, _>>()?;
    let addresses = servers.iter().map(|s| s.address().to_string()).collect();
    Ok((servers, addresses))
}

/// Resolves each address; a name with many addresses (a headless Service) gives all of them.
/// Returns the servers and the addresses that did not resolve.
pub fn resolve_servers(addresses: &[String]) -> (Vec<String>, Vec<ServerFailure>) {
    let (mut servers, mut failures) = (Vec::new(), Vec::new());
    for address in addresses {
        let bare = address.trim_start_matches("http://").trim_start_matches("https://");
        // IP literals and Unix sockets stay as given; names are looked up.
        if bare.parse::<std::net::SocketAddr>().is_ok() || bare.starts_with("unix:") {
            servers.push(bare.to_string());
            continue;
        }
        match bare.to_socket_addrs() {
            Ok(found) => {
                let mut found: Vec<String> = found.map(|a| a.to_string()).collect();
                found.dedup();
                match found.len() {
                    0 => {
                        failures.push(ServerFailure { server: address.clone(), error: "resolves to no address".into() })
                    }
                    1 => servers.push(bare.to_string()),
                    _ => servers.extend(found),
                }
            }
            Err(e) => failures.push(ServerFailure { server: address.clone(), error: format!("cannot resolve: {e}") }),
        }
    }
    servers.sort();
    servers.dedup();
    (servers, failures)
}

/// The servers of a job, and the local ones that live as long as this value.
pub struct Servers {
    /// Addresses to run on.
    pub addresses: Vec<String>,
    /// Given addresses that did not resolve (reported beside the job's own failures).
    pub unresolved: Vec<ServerFailure>,
    _local: Vec<LocalServer>,
}

impl Servers {
    /// The servers `--servers` names, or (none named) `local` local servers, default one per
    /// core. Refuses a list in which nothing resolves, naming the flag and each failure.
    pub fn from_flags(given: &[String], local: Option<usize>) -> Result<Servers, String> {
        if given.is_empty() {
            let n = local.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let (servers, addresses) =
                start_local_servers(n).map_err(|e| format!("cannot start local servers: {e}"))?;
            return Ok(Servers { addresses, unresolved: Vec::new(), _local: servers });
        }
        let (addresses, unresolved) = resolve_servers(given);
        if addresses.is_empty() {
            let why: Vec<String> = unresolved.iter().map(|f| format!("{}: {}", f.server, f.error)).collect();
            return Err(format!("invalid `--servers`: no server to run on ({})", why.join("; ")));
        }
        Ok(Servers { addresses, unresolved, _local: Vec::new() })
    }
}

/// Streaming clients that count a server as hung after `timeout_s` seconds without an answer.
pub fn client_options(timeout_s: f64) -> Result<ClientOptions, String> {
    if !(timeout_s > 0.0 && timeout_s.is_finite()) {
        return Err(format!("invalid `--timeout` {timeout_s}: a positive number of seconds"));
    }
    Ok(ClientOptions {
        streaming: true,
        timeout: std::time::Duration::from_secs_f64(timeout_s),
        ..ClientOptions::default()
    })
}
