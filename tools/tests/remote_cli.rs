//! The README's publish → clone → read walk-through, through the binary, against moto's S3
//! server on loopback: push (dry run, real, again), info/eval/export/mine/verify/gc on the
//! bucket, clone, and the exit code of a lost ref race.

mod common;
#[path = "../../tests/common/mod.rs"]
mod lib_common;
#[path = "../../tests/remote_common/mod.rs"]
mod remote_common;

use std::path::Path;
use std::process::{Command, Output};

use common::{s, stderr, stdout, EPOCH};
use serde_json::Value;

/// Runs the binary configured for the test S3 server through the usual AWS variables.
fn pp(cache: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_porepatch"))
        .args(args)
        .args(["--cache-dir", s(cache)])
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .env("AWS_ENDPOINT_URL", remote_common::s3_endpoint())
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", "testing")
        .env("AWS_SECRET_ACCESS_KEY", "testing")
        .env("AWS_REGION", "us-east-1")
        .output()
        .expect("spawn porepatch")
}

fn ok(cache: &Path, args: &[&str]) -> String {
    let o = pp(cache, args);
    assert!(
        o.status.success(),
        "porepatch {args:?} failed ({:?})\nstdout:\n{}\nstderr:\n{}",
        o.status,
        stdout(&o),
        stderr(&o)
    );
    stdout(&o)
}

fn json(cache: &Path, args: &[&str]) -> Value {
    let text = ok(cache, args);
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{args:?}: not JSON ({e}):\n{text}"))
}

#[test]
fn publish_clone_and_read_on_s3() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let local = dir.path().join("local");
    let bucket = remote_common::new_bucket("cli");
    let url = format!("s3://{bucket}/porepatch");
    ok(
        &cache,
        &[
            "demo",
            "--procedural",
            "--out",
            s(&local),
            "--subjects",
            "4",
            "--labels",
            "60",
            "--views",
            "4",
        ],
    );

    let plan = json(
        &cache,
        &["push", s(&local), &url, "demo", "--dry-run", "--json"],
    );
    assert_eq!(plan["dry_run"], true);
    let needed = plan["objects_needed"].as_u64().unwrap();
    assert_eq!(plan["objects_sent"].as_u64(), Some(needed));
    assert_eq!(
        pp(&cache, &["info", &url, "demo"]).status.code(),
        Some(2),
        "a dry run creates nothing"
    );

    let text = ok(&cache, &["push", s(&local), &url, "demo"]);
    assert!(
        text.contains(&format!("{needed} of {needed} objects sent")),
        "{text}"
    );
    let again = json(&cache, &["push", s(&local), &url, "demo", "--json"]);
    assert_eq!(
        (again["objects_sent"].as_u64(), again["bytes_sent"].as_u64()),
        (Some(0), Some(0))
    );

    let info_local = json(&cache, &["info", s(&local), "demo", "--json"]);
    let info_remote = json(&cache, &["info", &url, "demo", "--json"]);
    assert_eq!(info_local["version"], info_remote["version"]);
    assert_eq!(info_remote["store"]["remote"], true);
    assert!(ok(&cache, &["verify", &url]).starts_with("ok:"));

    let cloned = dir.path().join("cloned");
    ok(&cache, &["clone", &url, s(&cloned)]);
    assert_eq!(
        lib_common::tree(&local.join("objects")),
        lib_common::tree(&cloned.join("objects"))
    );
    assert!(ok(&cache, &["verify", s(&cloned)]).starts_with("ok:"));

    // Every reader works on the bucket and agrees with the local store.
    let eval = |store: &str| {
        let mut v = json(
            &cache,
            &["eval", store, "demo", "--descriptor", "raw", "--json"],
        );
        // Timings differ run to run; everything else must agree.
        for timing in ["describe_seconds", "patches_per_second"] {
            v.as_object_mut().unwrap().remove(timing);
        }
        v
    };
    assert_eq!(eval(s(&local)), eval(&url));
    let (ubc_local, ubc_remote) = (dir.path().join("ubc-l"), dir.path().join("ubc-r"));
    ok(
        &cache,
        &["export", "ubc", s(&local), "demo", "--out", s(&ubc_local)],
    );
    ok(
        &cache,
        &["export", "ubc", &url, "demo", "--out", s(&ubc_remote)],
    );
    assert_eq!(lib_common::tree(&ubc_local), lib_common::tree(&ubc_remote));
    for store in [s(&local).to_string(), url.clone()] {
        ok(
            &cache,
            &[
                "mine",
                &store,
                "demo",
                "--descriptor",
                "raw",
                "--k",
                "2",
                "--ref",
                "demo-hard",
            ],
        );
    }
    assert_eq!(
        json(&cache, &["info", s(&local), "demo-hard", "--json"])["version"],
        json(&cache, &["info", &url, "demo-hard", "--json"])["version"]
    );
    // `diff` reads the bucket as it reads the directory: the same report but for where.
    let diff = |store: &str, extra: &[&str]| {
        let mut args = vec!["diff", store, "demo", "demo-hard", "--json"];
        args.extend_from_slice(extra);
        let mut v = json(&cache, &args);
        for side in ["a", "b"] {
            v[side].as_object_mut().unwrap().remove("store");
        }
        v
    };
    let local_diff = diff(s(&local), &[]);
    assert_eq!(local_diff, diff(&url, &[]));
    assert_eq!(local_diff, diff(s(&local), &["--store-b", &url]));
    assert_eq!(local_diff["lineage"]["relation"], "a_ancestor_of_b");
    let gc = ok(&cache, &["gc", &url, "--dry-run", "--grace", "0s"]);
    assert!(gc.contains("would remove 0"), "{gc}");

    // A different history at the same ref: refused (exit 4) unless forced.
    let other = dir.path().join("other");
    ok(
        &cache,
        &[
            "demo",
            "--procedural",
            "--out",
            s(&other),
            "--seed",
            "9",
            "--subjects",
            "2",
            "--labels",
            "20",
        ],
    );
    let o = pp(&cache, &["push", s(&other), &url, "demo"]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("fast-forward"), "{}", stderr(&o));
    ok(&cache, &["push", s(&other), &url, "demo", "--force"]);
    assert_eq!(
        json(&cache, &["info", s(&other), "demo", "--json"])["version"],
        json(&cache, &["info", &url, "demo", "--json"])["version"]
    );
}

/// The binary with no AWS variable of this environment, pointed at the test server by options.
fn anonymous(cache: &Path, args: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_porepatch"));
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("AWS_") {
            cmd.env_remove(key);
        }
    }
    cmd.args(args)
        .args(["--cache-dir", s(cache)])
        .args([
            "--store-option",
            &format!("endpoint={}", remote_common::s3_endpoint()),
        ])
        .args([
            "--store-option",
            "allow_http=true",
            "--store-option",
            "region=us-east-1",
        ])
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .output()
        .expect("spawn porepatch")
}

/// With no credentials anywhere, the first command says where they come from and how to read
/// a public bucket, before any request (so never from the instance-metadata address); with
/// `skip_signature=true` the same bucket reads.
#[test]
fn without_credentials_the_error_names_their_sources_and_public_reads_work() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let local = dir.path().join("local");
    let bucket = remote_common::new_bucket("anon");
    remote_common::make_public(&bucket);
    let url = format!("s3://{bucket}/porepatch");
    ok(
        &cache,
        &[
            "demo",
            "--procedural",
            "--out",
            s(&local),
            "--subjects",
            "2",
            "--labels",
            "40",
        ],
    );
    ok(&cache, &["push", s(&local), &url, "demo"]);

    let refused = anonymous(&cache, &["info", &url, "demo"]);
    let said = stderr(&refused);
    assert_eq!(refused.status.code(), Some(2), "{said}");
    for words in [
        "credentials for s3://",
        "AWS_ACCESS_KEY_ID",
        "AWS_WEB_IDENTITY_TOKEN_FILE",
        "instance_metadata=true",
        "skip_signature=true",
    ] {
        assert!(said.contains(words), "missing {words:?} in: {said}");
    }
    assert!(!said.contains("169.254"), "{said}");

    let public = anonymous(
        &cache,
        &[
            "info",
            &url,
            "demo",
            "--json",
            "--store-option",
            "skip_signature=true",
        ],
    );
    assert!(public.status.success(), "{}", stderr(&public));
    let info: Value = serde_json::from_str(&stdout(&public)).unwrap();
    let local_info = json(&cache, &["info", s(&local), "demo", "--json"]);
    assert_eq!(info["version"], local_info["version"]);
}

/// Azure and GCS, like S3: with no credentials in the environment, options or `$HOME`, the first
/// command lists their sources and stops before any request (so never at the instance-metadata
/// address); the same options reach the backend once a source is named (here an unreachable
/// endpoint on loopback, so the error is a connection error, not the credential check).
#[test]
fn azure_and_gcs_without_credentials_name_their_sources_before_any_request() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_porepatch"));
        for (key, _) in std::env::vars_os() {
            let key_s = key.to_string_lossy();
            if key_s.starts_with("AZURE") || key_s.starts_with("GOOGLE") {
                cmd.env_remove(key);
            }
        }
        cmd.env("HOME", dir.path())
            .args(args)
            .args(["--cache-dir", s(&dir.path().join("cache"))])
            .output()
            .expect("spawn porepatch")
    };
    let cases: [(&str, &[&str], &str); 2] = [
        (
            "az://container/pp",
            &[
                "AZURE_STORAGE_ACCOUNT_KEY",
                "AZURE_USE_AZURE_CLI",
                "skip_signature=true",
            ],
            "account_name=devstoreaccount1",
        ),
        (
            "gs://bucket/pp",
            &[
                "GOOGLE_SERVICE_ACCOUNT",
                "application-default",
                "skip_signature=true",
            ],
            "base_url=http://127.0.0.1:9",
        ),
    ];
    for (url, words, option) in cases {
        let refused = run(&["info", url, "demo", "--store-option", option]);
        let said = stderr(&refused);
        assert_eq!(refused.status.code(), Some(2), "{url}: {said}");
        assert!(said.contains(&format!("credentials for {url}")), "{said}");
        for w in words.iter().chain(&["instance_metadata=true"]) {
            assert!(said.contains(w), "{url}: missing {w:?} in: {said}");
        }
        assert!(!said.contains("169.254"), "{said}");
    }
    // Named credentials pass the check: the error is then the backend's own.
    let azure = run(&[
        "info",
        "az://container/pp",
        "demo",
        "--store-option",
        "account_name=devstoreaccount1",
        "--store-option",
        "skip_signature=true",
        "--store-option",
        "endpoint=http://127.0.0.1:9",
        "--store-option",
        "allow_http=true",
        "--store-option",
        "retries=0",
    ]);
    let said = stderr(&azure);
    assert_ne!(azure.status.code(), Some(0), "{said}");
    assert!(!said.contains("credentials for"), "{said}");
    assert!(!said.contains("169.254"), "{said}");
}
