//! Where a store lives: a local directory or an object-store URL (SPEC.md §2.8), and the
//! options that say how to reach it and where its local cache is.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A store's location, parsed from what a user typed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    /// A directory on the local file system (a plain path or a `file://` URL).
    Local(PathBuf),
    /// An object store: `s3://`, `gs://`, `az://` (also `azure://`, `abfs(s)://`), `http(s)://`
    /// (read-only) or `memory://` (in-process, for tests).
    Remote(url::Url),
}

/// The URL schemes of remote stores.
pub const REMOTE_SCHEMES: &[&str] = &[
    "s3", "s3a", "gs", "az", "azure", "abfs", "abfss", "adl", "http", "https", "memory",
];

impl Location {
    /// Parses a path or URL. A `file://` URL and anything without `scheme://` is a local path;
    /// a scheme this crate does not know is refused (so a typo never becomes a local directory).
    pub fn parse(text: &str) -> Result<Location> {
        if let Some(rest) = text.strip_prefix("file://") {
            return Ok(Location::Local(PathBuf::from(rest)));
        }
        let Some((scheme, _)) = text.split_once("://") else {
            return Ok(Location::Local(PathBuf::from(text)));
        };
        if !REMOTE_SCHEMES.contains(&scheme.to_ascii_lowercase().as_str()) {
            return Err(Error::input(
                "store location",
                text,
                format!(
                    "unknown scheme {scheme}://; use a path, file://, or one of {}",
                    REMOTE_SCHEMES.join("://, ") + "://"
                ),
            ));
        }
        let url = url::Url::parse(text)
            .map_err(|e| Error::input("store location", text, format!("not a valid URL: {e}")))?;
        if url.query().is_some() || url.fragment().is_some() {
            return Err(Error::input(
                "store location",
                text,
                "a store URL has no query or fragment (pass settings with --store-option)",
            ));
        }
        Ok(Location::Remote(url))
    }

    /// Parses a path given as a `Path` (a URL passed through a `PathBuf` argument included).
    pub fn from_path(path: &Path) -> Result<Location> {
        match path.to_str() {
            Some(text) => Location::parse(text),
            None => Ok(Location::Local(path.to_path_buf())),
        }
    }

    /// The location as a user would type it (a URL without a trailing slash, or a path).
    pub fn display(&self) -> String {
        match self {
            Location::Local(p) => p.display().to_string(),
            Location::Remote(u) => u.as_str().trim_end_matches('/').to_string(),
        }
    }
}

/// How to open a store: backend settings and the local object cache.
#[derive(Clone, Debug, Default)]
#[non_exhaustive]
pub struct StoreOptions {
    /// `key=value` settings for the backend, on top of its environment variables (for S3 the
    /// `AWS_*` variables: `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`, `AWS_ACCESS_KEY_ID`, …; for GCS
    /// `GOOGLE_*`; for Azure `AZURE_*`). Keys are `object_store`'s configuration keys
    /// (`endpoint`, `region`, `allow_http`, `timeout`, …) plus porepatch's own `retries` (per
    /// request, default 5), `retry_timeout_s` (default 60), `concurrency` (parallel object
    /// transfers, default 8) and `part_size` (multipart part size, default 16m; smaller objects
    /// go in one request).
    pub settings: Vec<(String, String)>,
    /// The object cache directory (default `$XDG_CACHE_HOME/porepatch`, else
    /// `$HOME/.cache/porepatch`).
    pub cache_dir: Option<PathBuf>,
    /// The cache's byte limit (default: unbounded).
    pub cache_limit: Option<u64>,
}

impl StoreOptions {
    /// Adds a backend setting.
    pub fn setting(mut self, key: impl Into<String>, value: impl Into<String>) -> Self {
        self.settings.push((key.into(), value.into()));
        self
    }

    /// Sets the cache directory.
    pub fn cache_dir(mut self, dir: impl Into<PathBuf>) -> Self {
        self.cache_dir = Some(dir.into());
        self
    }

    /// Sets the cache limit in bytes.
    pub fn cache_limit(mut self, bytes: Option<u64>) -> Self {
        self.cache_limit = bytes;
        self
    }

    /// Parses `key=value` (the CLI's `--store-option`).
    pub fn parse_setting(text: &str) -> Result<(String, String)> {
        match text.split_once('=') {
            Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_string(), v.to_string())),
            _ => Err(Error::input(
                "store option",
                text,
                "expected key=value, e.g. endpoint=http://127.0.0.1:9000",
            )),
        }
    }

    /// The cache directory in effect.
    pub fn resolved_cache_dir(&self) -> Result<PathBuf> {
        if let Some(dir) = &self.cache_dir {
            return Ok(dir.clone());
        }
        let from = |var: &str| std::env::var_os(var).filter(|v| !v.is_empty());
        if let Some(xdg) = from("XDG_CACHE_HOME") {
            return Ok(PathBuf::from(xdg).join("porepatch"));
        }
        if let Some(home) = from("HOME") {
            return Ok(PathBuf::from(home).join(".cache").join("porepatch"));
        }
        Err(Error::input(
            "cache directory",
            "<unset>",
            "neither XDG_CACHE_HOME nor HOME is set: pass a cache directory (--cache-dir)",
        ))
    }
}

/// Parses a byte size: a number with an optional `k`, `m`, `g`, `t` (powers of 1024) or `kb`,
/// `mb`, `gb`, `tb` (powers of 1000) suffix, e.g. `512m`, `10gb`, `4096`.
pub fn parse_bytes(text: &str) -> Result<u64> {
    let lower = text.trim().to_ascii_lowercase();
    let split = lower
        .find(|c: char| !c.is_ascii_digit())
        .unwrap_or(lower.len());
    let (digits, unit) = lower.split_at(split);
    let scale: u64 = match unit.trim() {
        "" | "b" => 1,
        "k" | "kib" => 1 << 10,
        "m" | "mib" => 1 << 20,
        "g" | "gib" => 1 << 30,
        "t" | "tib" => 1 << 40,
        "kb" => 1_000,
        "mb" => 1_000_000,
        "gb" => 1_000_000_000,
        "tb" => 1_000_000_000_000,
        _ => u64::MAX,
    };
    digits
        .parse::<u64>()
        .ok()
        .filter(|_| scale != u64::MAX)
        .and_then(|n| n.checked_mul(scale))
        .ok_or_else(|| {
            Error::input(
                "byte size",
                text,
                "a number with an optional k|m|g|t (1024s) or kb|mb|gb|tb (1000s) suffix",
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_and_urls() {
        assert_eq!(
            Location::parse("a/b").unwrap(),
            Location::Local("a/b".into())
        );
        assert_eq!(
            Location::parse("file:///x/y").unwrap(),
            Location::Local("/x/y".into())
        );
        let Location::Remote(u) = Location::parse("s3://bucket/pre/fix").unwrap() else {
            panic!("s3 is remote")
        };
        assert_eq!(u.host_str(), Some("bucket"));
        assert!(Location::parse("ftp://x/y").is_err());
        assert!(Location::parse("s3://b/p?x=1").is_err());
        assert_eq!(Location::parse("s3://b/p/").unwrap().display(), "s3://b/p");
    }

    #[test]
    fn byte_sizes() {
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert_eq!(parse_bytes("512m").unwrap(), 512 << 20);
        assert_eq!(parse_bytes("10GB").unwrap(), 10_000_000_000);
        assert!(parse_bytes("10x").is_err());
        assert!(parse_bytes("99999999999999999999t").is_err());
        assert!(parse_bytes("").is_err());
    }
}
