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
    let found = if program.contains('/') {
        Path::new(program).is_file()
    } else {
        std::env::var_os("PATH")
            .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(program).is_file()))
    };
    assert!(
        found,
        "{program} not found: .ci/run installs it (or set its POREPATCH_* variable)"
    );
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

/// A server program: `$env`, the CI venv's copy at `venv_path`, else `name` on `PATH`.
fn program(env: &str, venv_path: &str, name: &str) -> String {
    if let Ok(p) = std::env::var(env) {
        return p;
    }
    let venv = repo_root().join(venv_path);
    if venv.is_file() {
        return venv.display().to_string();
    }
    name.into()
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
            let program = program(
                "POREPATCH_MOTO_SERVER",
                ".venv/bin/moto_server",
                "moto_server",
            );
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
    http_request_with_body(endpoint, method, path, "")
}

/// One raw HTTP/1.1 request with `body`; returns the status code.
pub fn http_request_with_body(endpoint: &str, method: &str, path: &str, body: &str) -> u16 {
    let hostport = endpoint.trim_start_matches("http://");
    let mut stream = TcpStream::connect(hostport).expect("connect to the S3 server");
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {hostport}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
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

/// Makes `bucket` publicly readable: a bucket policy letting anyone get and list its objects,
/// as a public dataset bucket has (the S3 server refuses unsigned reads of private objects).
pub fn make_public(bucket: &str) {
    allow_anyone(bucket, &["s3:GetObject", "s3:ListBucket"]);
}

/// A bucket policy letting anyone (unsigned requests, such as [`http_request`]'s) do `actions`.
pub fn allow_anyone(bucket: &str, actions: &[&str]) {
    let actions = actions
        .iter()
        .map(|a| format!("\"{a}\""))
        .collect::<Vec<_>>()
        .join(",");
    let policy = format!(
        r#"{{"Version":"2012-10-17","Statement":[{{"Effect":"Allow","Principal":"*","Action":[{actions}],"Resource":["arn:aws:s3:::{bucket}","arn:aws:s3:::{bucket}/*"]}}]}}"#
    );
    let status =
        http_request_with_body(s3_endpoint(), "PUT", &format!("/{bucket}?policy"), &policy);
    assert!(
        status == 200 || status == 204,
        "bucket policy of {bucket}: {status}"
    );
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

/// The AWS environment variables that point a `porepatch` process at the test S3 server.
pub fn aws_env() -> Vec<(&'static str, String)> {
    vec![
        ("AWS_ENDPOINT_URL", s3_endpoint().to_string()),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "testing".into()),
        ("AWS_SECRET_ACCESS_KEY", "testing".into()),
        ("AWS_REGION", "us-east-1".into()),
    ]
}

/// Store options for the test S3 server with a cache at `cache`.
pub fn s3_options(cache: &Path) -> StoreOptions {
    s3_settings()
        .into_iter()
        .fold(StoreOptions::default().cache_dir(cache), |o, (k, v)| {
            o.setting(k, v)
        })
}

/// Store options reaching the test S3 server through `endpoint` (a proxy in front of it).
pub fn s3_options_via(endpoint: &str, cache: &Path) -> StoreOptions {
    s3_settings()
        .into_iter()
        .filter(|(k, _)| k != "endpoint")
        .fold(StoreOptions::default().cache_dir(cache), |o, (k, v)| {
            o.setting(k, v)
        })
        .setting("endpoint", endpoint)
}

/// A new zstd store at `s3://<fresh bucket>/pp` (cache under `cache`): its URL and the store.
pub fn new_s3_store(tag: &str, cache: &Path) -> (String, porepatch::Store) {
    let url = format!("s3://{}/pp", new_bucket(tag));
    let store = porepatch::Store::create_with(&url, porepatch::Encoding::Zstd, &s3_options(cache))
        .expect("create the S3 store");
    (url, store)
}

/// Azurite's blob endpoint (the account URL's base). `object_store`'s emulator mode reads it
/// from `AZURITE_BLOB_STORAGE_URL` (exported by `.ci/run`); when unset, Azurite is started here
/// on its default port, 10000, which is where that mode then looks.
pub fn azurite_url() -> &'static str {
    static SERVER: OnceLock<S3Server> = OnceLock::new();
    &SERVER
        .get_or_init(|| {
            if let Ok(endpoint) = std::env::var("AZURITE_BLOB_STORAGE_URL") {
                return S3Server {
                    endpoint,
                    _child: None,
                };
            }
            let data =
                std::env::temp_dir().join(format!("porepatch-azurite-{}", std::process::id()));
            let data = data.display().to_string();
            let mut child = spawn_tied(
                &program(
                    "POREPATCH_AZURITE",
                    ".venv/azurite/node_modules/.bin/azurite-blob",
                    "azurite-blob",
                ),
                &[
                    "--blobHost",
                    "127.0.0.1",
                    "--blobPort",
                    "10000",
                    "--location",
                    &data,
                    "--skipApiVersionCheck",
                    "--silent",
                ],
            );
            wait_for_port(10000, "azurite-blob", &mut child);
            S3Server {
                endpoint: "http://127.0.0.1:10000".into(),
                _child: Some(std::sync::Mutex::new(child)),
            }
        })
        .endpoint
}

/// Creates a container on Azurite (a SharedKey-signed request with the emulator's published
/// development key, signed by Python's standard library); returns its name.
pub fn new_container(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let name = format!(
        "pp-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    );
    let status = Command::new("python3")
        .args(["-c", CREATE_CONTAINER, azurite_url(), &name])
        .status()
        .expect("run python3");
    assert!(
        status.success(),
        "create container {name} on {}",
        azurite_url()
    );
    name
}

const CREATE_CONTAINER: &str = r#"
import base64, hashlib, hmac, sys, urllib.parse, urllib.request
from email.utils import formatdate
base, container = sys.argv[1].rstrip("/"), sys.argv[2]
account = "devstoreaccount1"
key = base64.b64decode("Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw==")
date, version, ctype = formatdate(usegmt=True), "2021-08-06", "application/octet-stream"
path = "/" + account + "/" + container
to_sign = "PUT" + "\n" * 5 + ctype + "\n" * 7 + "x-ms-date:" + date + "\nx-ms-version:" + version + "\n/" + account + path + "\nrestype:container"
sig = base64.b64encode(hmac.new(key, to_sign.encode(), hashlib.sha256).digest()).decode()
req = urllib.request.Request(base + path + "?restype=container", method="PUT", data=b"", headers={
    "Content-Type": ctype, "x-ms-date": date, "x-ms-version": version,
    "Authorization": "SharedKey " + account + ":" + sig})
assert urllib.request.urlopen(req, timeout=30).status == 201
"#;

/// Store options for Azurite (emulator mode: the development account and key) with a cache.
pub fn azure_options(cache: &Path) -> StoreOptions {
    azurite_url();
    StoreOptions::default()
        .cache_dir(cache)
        .setting("use_emulator", "true")
        .setting("retries", "2")
        .setting("retry_timeout_s", "20")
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
