//! Real servers on loopback for the remote-store tests: moto's S3 server (started by `.ci/run`,
//! which exports `POREPATCH_TEST_S3_ENDPOINT`; started here when that is unset) and Python's
//! static file server for `http://` stores. A missing server fails the test, never skips it.
#![allow(dead_code)]

pub mod fault_proxy;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use porepatch::StoreOptions;

/// A free loopback port (bound, then released for the server to take).
pub fn free_port() -> u16 {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
    listener.local_addr().unwrap().port()
}

/// Waits until something accepts connections on `port` (servers take seconds to start).
fn wait_for_port(port: u16, what: &str, child: &mut Child) {
    let start = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        if let Ok(Some(status)) = child.try_wait() {
            panic!("{what} exited at start ({status}); is it installed? (.ci/run installs it)");
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "{what} did not listen on 127.0.0.1:{port} within 60 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Runs `program args…` so that it dies with the test process: a shell waits on its stdin
/// (held by the returned child) and kills the server when the pipe closes.
fn spawn_tied(program: &str, args: &[&str]) -> Child {
    let quoted: Vec<String> = std::iter::once(program)
        .chain(args.iter().copied())
        .map(|a| format!("'{}'", a.replace('\'', "'\\''")))
        .collect();
    let script = format!(
        "{} >/dev/null 2>&1 & pid=$!; cat >/dev/null; kill $pid",
        quoted.join(" ")
    );
    Command::new("bash")
        .arg("-c")
        .arg(script)
        .stdin(Stdio::piped())
        .spawn()
        .expect("spawn bash")
}

fn repo_root() -> PathBuf {
    // Both the library's and the CLI's tests include this file; find the workspace root.
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    if here.join("tools").is_dir() {
        here
    } else {
        here.parent().unwrap().to_path_buf()
    }
}

/// The `moto_server` executable: `$POREPATCH_MOTO_SERVER`, the CI venv's, else `PATH`'s.
fn moto_program() -> String {
    if let Ok(p) = std::env::var("POREPATCH_MOTO_SERVER") {
        return p;
    }
    let venv = repo_root().join(".venv/bin/moto_server");
    if venv.is_file() {
        return venv.display().to_string();
    }
    "moto_server".into()
}

struct S3Server {
    endpoint: String,
    _child: Option<std::sync::Mutex<Child>>,
}

/// The S3 endpoint for this test process.
pub fn s3_endpoint() -> &'static str {
    static SERVER: OnceLock<S3Server> = OnceLock::new();
    &SERVER
        .get_or_init(|| {
            if let Ok(endpoint) = std::env::var("POREPATCH_TEST_S3_ENDPOINT") {
                return S3Server {
                    endpoint,
                    _child: None,
                };
            }
            let port = free_port();
            let program = moto_program();
            let mut child = spawn_tied(&program, &["-H", "127.0.0.1", "-p", &port.to_string()]);
            wait_for_port(port, "moto_server", &mut child);
            S3Server {
                endpoint: format!("http://127.0.0.1:{port}"),
                _child: Some(std::sync::Mutex::new(child)),
            }
        })
        .endpoint
}

/// One raw HTTP/1.1 request without a body; returns the status code.
pub fn http_request(endpoint: &str, method: &str, path: &str) -> u16 {
    let hostport = endpoint.trim_start_matches("http://");
    let mut stream = TcpStream::connect(hostport).expect("connect to the S3 server");
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {hostport}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut response = String::new();
    let _ = stream.read_to_string(&mut response);
    response
        .split_whitespace()
        .nth(1)
        .and_then(|code| code.parse().ok())
        .unwrap_or_else(|| panic!("no HTTP status in {response:?}"))
}

/// A fresh bucket on the S3 server; returns its name.
pub fn new_bucket(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let name = format!(
        "pp-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    );
    let status = http_request(s3_endpoint(), "PUT", &format!("/{name}"));
    assert_eq!(status, 200, "create bucket {name}");
    name
}

/// The `key=value` settings that reach the test S3 server.
pub fn s3_settings() -> Vec<(String, String)> {
    [
        ("endpoint", s3_endpoint()),
        ("allow_http", "true"),
        ("access_key_id", "testing"),
        ("secret_access_key", "testing"),
        ("region", "us-east-1"),
        ("retries", "2"),
        ("retry_timeout_s", "20"),
    ]
    .iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

/// Store options for the test S3 server with a cache at `cache`.
pub fn s3_options(cache: &Path) -> StoreOptions {
    s3_settings()
        .into_iter()
        .fold(StoreOptions::default().cache_dir(cache), |o, (k, v)| {
            o.setting(k, v)
        })
}

/// A static file server (Python's `http.server`) over `dir`; stops when dropped.
pub struct HttpServer {
    /// `http://127.0.0.1:PORT`
    pub url: String,
    child: Child,
}

impl HttpServer {
    /// Serves `dir` on a free loopback port.
    pub fn serve(dir: &Path) -> HttpServer {
        let port = free_port();
        let dir = dir.display().to_string();
        let mut child = spawn_tied(
            "python3",
            &[
                "-m",
                "http.server",
                "--bind",
                "127.0.0.1",
                "--directory",
                &dir,
                &port.to_string(),
            ],
        );
        wait_for_port(port, "python3 -m http.server", &mut child);
        HttpServer {
            url: format!("http://127.0.0.1:{port}"),
            child,
        }
    }
}

impl Drop for HttpServer {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}
