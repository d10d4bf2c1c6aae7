//! A fault-injecting HTTP proxy on loopback, in front of the S3 server: each request is
//! forwarded on a fresh upstream connection, and the requests a [`Plan`] picks get a fault
//! instead of (or in the middle of) the real response.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What goes wrong with a picked request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// The response's headers and half its body, then the connection closes.
    ResetMidBody,
    /// `503 Slow Down` without reaching the server.
    Unavailable,
    /// Nothing for `Duration`, then the connection closes.
    Stall(Duration),
    /// Full headers (the true Content-Length) and all of the body but its last byte.
    TruncatedBody,
}

/// Which requests get the fault.
#[derive(Clone, Copy, Debug)]
pub struct Plan {
    pub fault: Fault,
    /// Of the requests with this method (`None`: any), …
    pub method: Option<&'static str>,
    /// … every `every`-th (1 = all) …
    pub every: u64,
    /// … from this one on (0-based, counting only those requests).
    pub after: u64,
}

impl Plan {
    /// No faults.
    pub fn none() -> Plan {
        Plan {
            fault: Fault::Unavailable,
            every: 0,
            after: u64::MAX,
            method: None,
        }
    }

    fn matches(&self, method: &str) -> bool {
        self.method.is_none_or(|m| m == method)
    }

    fn picks(&self, n: u64) -> bool {
        self.every > 0 && n >= self.after && (n - self.after).is_multiple_of(self.every)
    }
}

/// A running proxy; stops accepting when dropped.
pub struct FaultProxy {
    /// `http://127.0.0.1:PORT`
    pub endpoint: String,
    plan: Arc<Mutex<Plan>>,
    /// Requests seen, requests the plan's method filter matched, and faults injected.
    pub requests: Arc<AtomicU64>,
    pub matched: Arc<AtomicU64>,
    pub faults: Arc<AtomicU64>,
    /// Requests that carried an `Authorization` header (a signed request).
    pub signed: Arc<AtomicU64>,
    /// `METHOD /path` of every request, in arrival order, with ` [range]` after a request that
    /// carries a Range header.
    pub log: Arc<Mutex<Vec<String>>>,
    stop: Arc<AtomicBool>,
}

impl FaultProxy {
    /// Proxies to `upstream` (`http://host:port`) with `plan`.
    pub fn start(upstream: &str, plan: Plan) -> FaultProxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let endpoint = format!("http://{}", listener.local_addr().unwrap());
        let proxy = FaultProxy {
            endpoint,
            plan: Arc::new(Mutex::new(plan)),
            requests: Arc::default(),
            matched: Arc::default(),
            faults: Arc::default(),
            signed: Arc::default(),
            log: Arc::default(),
            stop: Arc::default(),
        };
        let upstream = upstream.trim_start_matches("http://").to_string();
        let (plan, requests, stop) = (
            proxy.plan.clone(),
            proxy.requests.clone(),
            proxy.stop.clone(),
        );
        let counters = (
            proxy.matched.clone(),
            proxy.faults.clone(),
            proxy.log.clone(),
            proxy.signed.clone(),
        );
        std::thread::spawn(move || {
            for client in listener.incoming() {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let Ok(client) = client else { continue };
                requests.fetch_add(1, Ordering::Relaxed);
                let (plan, counters, upstream) = (plan.clone(), counters.clone(), upstream.clone());
                std::thread::spawn(move || {
                    let _ = serve(
                        client,
                        &upstream,
                        &plan,
                        &counters.0,
                        &counters.1,
                        &counters.2,
                        &counters.3,
                    );
                });
            }
        });
        proxy
    }

    /// Replaces the plan (request numbering goes on).
    pub fn set_plan(&self, plan: Plan) {
        *self.plan.lock().unwrap() = plan;
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the accept loop so it sees the flag.
        let _ = TcpStream::connect(self.endpoint.trim_start_matches("http://"));
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// Reads one request (headers and a Content-Length body).
fn read_request(client: &mut TcpStream) -> std::io::Result<(Vec<u8>, Vec<u8>)> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 65536];
    let head_end = loop {
        if let Some(i) = find(&buf, b"\r\n\r\n") {
            break i + 4;
        }
        let n = client.read(&mut chunk)?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_string();
    let length: usize = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse().ok())?
        })
        .unwrap_or(0);
    let mut body = buf[head_end..].to_vec();
    while body.len() < length {
        let n = client.read(&mut chunk)?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        body.extend_from_slice(&chunk[..n]);
    }
    Ok((buf[..head_end].to_vec(), body))
}

/// Sets `Connection: close` on a header block (so neither side reuses the connection).
fn close_connection(head: &[u8]) -> Vec<u8> {
    let text = String::from_utf8_lossy(head);
    let mut lines: Vec<&str> = text
        .trim_end_matches("\r\n")
        .split("\r\n")
        .filter(|l| {
            !l.split_once(':')
                .is_some_and(|(k, _)| k.eq_ignore_ascii_case("connection"))
        })
        .collect();
    lines.push("Connection: close");
    format!("{}\r\n\r\n", lines.join("\r\n")).into_bytes()
}

fn serve(
    mut client: TcpStream,
    upstream: &str,
    plan: &Mutex<Plan>,
    matched: &AtomicU64,
    faults: &AtomicU64,
    log: &Mutex<Vec<String>>,
    signed: &AtomicU64,
) -> std::io::Result<()> {
    let (head, body) = read_request(&mut client)?;
    if String::from_utf8_lossy(&head).lines().any(|l| {
        l.split_once(':')
            .is_some_and(|(k, _)| k.eq_ignore_ascii_case("authorization"))
    }) {
        signed.fetch_add(1, Ordering::Relaxed);
    }
    let line = String::from_utf8_lossy(&head)
        .lines()
        .next()
        .unwrap_or("")
        .to_string();
    let mut words = line.split_whitespace();
    let method = words.next().unwrap_or("").to_string();
    // A resumed download (a Range request) is marked, so tests can count restarts and resumes.
    let ranged = String::from_utf8_lossy(&head).lines().any(|l| {
        l.split_once(':')
            .is_some_and(|(k, _)| k.eq_ignore_ascii_case("range"))
    });
    log.lock().unwrap().push(format!(
        "{method} {}{}",
        words.next().unwrap_or(""),
        if ranged { " [range]" } else { "" }
    ));
    // The plan in force when the request arrived; numbering counts matching requests only.
    let plan = *plan.lock().unwrap();
    let fault = plan
        .matches(&method)
        .then(|| matched.fetch_add(1, Ordering::Relaxed))
        .filter(|&n| plan.picks(n))
        .map(|_| plan.fault);
    if fault.is_some() {
        faults.fetch_add(1, Ordering::Relaxed);
    }
    match fault {
        Some(Fault::Unavailable) => {
            let body = "<Error><Code>SlowDown</Code><Message>injected 503</Message></Error>";
            write!(
                client,
                "HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/xml\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            )?;
            return Ok(());
        }
        Some(Fault::Stall(d)) => {
            std::thread::sleep(d);
            return Ok(());
        }
        _ => {}
    }
    let mut up = TcpStream::connect(upstream)?;
    up.write_all(&close_connection(&head))?;
    up.write_all(&body)?;
    let mut response = Vec::new();
    up.read_to_end(&mut response)?;
    let head_end = find(&response, b"\r\n\r\n").map_or(response.len(), |i| i + 4);
    let (resp_head, resp_body) = response.split_at(head_end);
    client.write_all(&close_connection(resp_head))?;
    match fault {
        Some(Fault::ResetMidBody) if resp_body.len() > 1 => {
            client.write_all(&resp_body[..resp_body.len() / 2])?;
            let _ = client.shutdown(std::net::Shutdown::Both);
        }
        Some(Fault::TruncatedBody) if !resp_body.is_empty() => {
            client.write_all(&resp_body[..resp_body.len() - 1])?;
            let _ = client.shutdown(std::net::Shutdown::Both);
        }
        _ => client.write_all(resp_body)?,
    }
    Ok(())
}
