//! Building an `object_store` backend from a URL, the environment and `key=value` settings.

use std::collections::HashMap;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use object_store::memory::InMemory;
use object_store::path::Path as KeyPath;
use object_store::{ObjectStore, RetryConfig};

use super::{Backend, Remote};
use crate::error::{Error, Result};

/// porepatch's own settings (not passed to the backend).
struct Tuning {
    retries: usize,
    retry_timeout: Duration,
    concurrency: usize,
    part_bytes: usize,
    /// Credentials may come from the cloud's instance-metadata service (an EC2 instance's role,
    /// an Azure VM's managed identity, a GCE instance's service account). Off unless asked for,
    /// so that a machine without credentials says so at once instead of failing on a request
    /// to 169.254.169.254.
    instance_metadata: bool,
}

/// In-process `memory://NAME` stores: one per name for the life of the process, so that opening
/// the same URL twice reaches the same objects (as a real remote would).
static MEMORY: Mutex<Option<HashMap<String, Arc<InMemory>>>> = Mutex::new(None);

fn memory_store(name: &str) -> Arc<InMemory> {
    // A poisoned lock only means another thread panicked while inserting; the map is intact.
    let mut guard = MEMORY.lock().unwrap_or_else(|p| p.into_inner());
    guard
        .get_or_insert_with(HashMap::new)
        .entry(name.to_string())
        .or_insert_with(|| Arc::new(InMemory::new()))
        .clone()
}

fn setting_error(url: &url::Url, key: &str, value: &str, rule: impl Into<String>) -> Error {
    Error::input(format!("store option {key} for {url}"), value, rule)
}

/// Splits porepatch's own settings off the backend's.
fn tuning(
    url: &url::Url,
    settings: &[(String, String)],
) -> Result<(Tuning, Vec<(String, String)>)> {
    let mut tuning = Tuning {
        retries: 5,
        retry_timeout: Duration::from_secs(60),
        concurrency: 8,
        part_bytes: super::DEFAULT_PART_BYTES,
        instance_metadata: false,
    };
    let mut rest = Vec::new();
    for (key, value) in settings {
        let number = || {
            value
                .parse::<u64>()
                .map_err(|_| setting_error(url, key, value, "must be a non-negative integer"))
        };
        match key.as_str() {
            "retries" => tuning.retries = number()?.min(100) as usize,
            "retry_timeout_s" => tuning.retry_timeout = Duration::from_secs(number()?.min(3600)),
            "concurrency" => {
                tuning.concurrency = match number()? {
                    n @ 1..=256 => n as usize,
                    _ => return Err(setting_error(url, key, value, "must be 1..=256")),
                }
            }
            "part_size" => {
                tuning.part_bytes = match crate::store::parse_bytes(value) {
                    Ok(n) if (super::MIN_PART_BYTES as u64..=(1 << 30)).contains(&n) => n as usize,
                    _ => return Err(setting_error(url, key, value, "a byte size from 5m to 1g")),
                }
            }
            "instance_metadata" => {
                tuning.instance_metadata = truthy(value)
                    .ok_or_else(|| setting_error(url, key, value, "must be true or false"))?
            }
            _ => rest.push((key.to_ascii_lowercase(), value.clone())),
        }
    }
    Ok((tuning, rest))
}

/// Applies `settings` through the backend's typed configuration keys; an unknown key is an
/// error (a typo must not be silently ignored).
macro_rules! configure {
    ($builder:expr, $key:ty, $url:expr, $settings:expr) => {{
        let mut builder = $builder;
        for (k, v) in $settings {
            let key = <$key>::from_str(k).map_err(|e| setting_error($url, k, v, e.to_string()))?;
            builder = builder.with_config(key, v.clone());
        }
        builder
    }};
}

/// `true`/`false` as object_store reads them (`1`, `on`, `yes`, `y` are true too).
fn truthy(value: &str) -> Option<bool> {
    match value.to_ascii_lowercase().as_str() {
        "1" | "true" | "on" | "yes" | "y" => Some(true),
        "0" | "false" | "off" | "no" | "n" => Some(false),
        _ => None,
    }
}

/// Where S3 credentials come from, for the error when none is found.
const S3_CREDENTIAL_HELP: &str = "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY \
(or the store options access_key_id and secret_access_key), AWS_WEB_IDENTITY_TOKEN_FILE and \
AWS_ROLE_ARN, AWS_CONTAINER_CREDENTIALS_RELATIVE_URI, or AWS_CONTAINER_CREDENTIALS_FULL_URI and \
AWS_CONTAINER_AUTHORIZATION_TOKEN_FILE; on an EC2 instance, --store-option instance_metadata=true \
uses the instance's role; a public bucket needs none: --store-option skip_signature=true (or \
AWS_SKIP_SIGNATURE=true)";

/// Where Azure credentials come from, for the error when none is found.
const AZURE_CREDENTIAL_HELP: &str = "set AZURE_STORAGE_ACCOUNT_KEY, AZURE_STORAGE_SAS_KEY or \
AZURE_STORAGE_TOKEN (or the store options access_key, sas_key, token), AZURE_CLIENT_ID with \
AZURE_CLIENT_SECRET or AZURE_FEDERATED_TOKEN_FILE and AZURE_TENANT_ID, or AZURE_USE_AZURE_CLI=true; \
on an Azure VM, --store-option instance_metadata=true uses its managed identity; a public \
container needs none: --store-option skip_signature=true";

/// Where GCS credentials come from, for the error when none is found.
const GCS_CREDENTIAL_HELP: &str = "set GOOGLE_SERVICE_ACCOUNT (a key file's path), \
GOOGLE_SERVICE_ACCOUNT_KEY (the key itself) or GOOGLE_APPLICATION_CREDENTIALS (or the store \
options service_account, service_account_key, application_credentials, bearer_token), or run \
`gcloud auth application-default login`; on a GCE instance, --store-option \
instance_metadata=true uses its service account; a public bucket needs none: --store-option \
skip_signature=true";

/// Refuses a store with no source of credentials before any request: object_store would
/// otherwise fall back to the cloud's instance-metadata service, which off a cloud machine
/// fails (or hangs) with a message about 169.254.169.254 that names no fix.
fn require_credentials(url: &url::Url, tuning: &Tuning, found: bool, help: &str) -> Result<()> {
    if found || tuning.instance_metadata {
        return Ok(());
    }
    Err(Error::input(
        format!("credentials for {url}"),
        "none found",
        help,
    ))
}

/// A configuration value that is present and not empty.
fn is_set(value: Option<String>) -> bool {
    value.is_some_and(|v| !v.is_empty())
}

/// A configuration value that reads as true (see [`truthy`]).
fn is_true(value: Option<String>) -> bool {
    value.and_then(|v| truthy(&v)) == Some(true)
}

/// Whether an S3 configuration names a source of credentials other than instance metadata.
fn s3_credentials(config: impl Fn(object_store::aws::AmazonS3ConfigKey) -> Option<String>) -> bool {
    use object_store::aws::AmazonS3ConfigKey as K;
    let set = |key| is_set(config(key));
    set(K::AccessKeyId)
        || set(K::SecretAccessKey)
        || (set(K::WebIdentityTokenFile) && set(K::RoleArn))
        || set(K::ContainerCredentialsRelativeUri)
        || (set(K::ContainerCredentialsFullUri) && set(K::ContainerAuthorizationTokenFile))
        || is_true(config(K::SkipSignature))
        || set(K::MetadataEndpoint)
}

/// Whether an Azure configuration names credentials, or a managed identity explicitly (a client,
/// object or resource id, an MSI endpoint, a credential type), rather than falling back to one.
fn azure_credentials(
    config: impl Fn(object_store::azure::AzureConfigKey) -> Option<String>,
) -> bool {
    use object_store::azure::AzureConfigKey as K;
    let set = |key| is_set(config(key));
    let yes = |key| is_true(config(key));
    set(K::AccessKey)
        || set(K::SasKey)
        || set(K::Token)
        || set(K::ClientId)
        || set(K::ObjectId)
        || set(K::MsiResourceId)
        || set(K::MsiEndpoint)
        || set(K::FabricSessionToken)
        || config(K::CredentialType).is_some_and(|v| v != "auto")
        || yes(K::UseEmulator)
        || yes(K::UseAzureCli)
        || yes(K::SkipSignature)
}

/// Whether a GCS configuration names credentials, or gcloud's application-default credentials
/// file exists (object_store reads it from `$HOME` by itself).
fn gcs_credentials(config: impl Fn(object_store::gcp::GoogleConfigKey) -> Option<String>) -> bool {
    use object_store::gcp::GoogleConfigKey as K;
    let set = |key| is_set(config(key));
    let adc = std::env::var_os("HOME").is_some_and(|home| {
        std::path::Path::new(&home)
            .join(".config/gcloud/application_default_credentials.json")
            .exists()
    });
    set(K::ServiceAccount)
        || set(K::ServiceAccountKey)
        || set(K::ApplicationCredentials)
        || set(K::BearerToken)
        || is_true(config(K::SkipSignature))
        || adc
}

fn backend_error(url: &url::Url, source: object_store::Error) -> Error {
    Error::Remote {
        store: url.as_str().trim_end_matches('/').to_string(),
        op: "connect",
        key: String::new(),
        source: Box::new(source),
    }
}

/// Connects to the store at `url` (see [`super::super::StoreOptions::settings`]).
pub(crate) fn connect(url: &url::Url, settings: &[(String, String)]) -> Result<Remote> {
    super::install_tls_provider();
    let (tuning, settings) = tuning(url, settings)?;
    let retry = RetryConfig {
        max_retries: tuning.retries,
        retry_timeout: tuning.retry_timeout,
        ..RetryConfig::default()
    };
    let scheme = url.scheme().to_ascii_lowercase();
    let fail = |e| backend_error(url, e);
    let (store, backend, prefix): (Arc<dyn ObjectStore>, Backend, &str) = match scheme.as_str() {
        "memory" => {
            if !settings.is_empty() {
                return Err(setting_error(
                    url,
                    &settings[0].0,
                    &settings[0].1,
                    "memory:// takes no settings",
                ));
            }
            let name = url.host_str().unwrap_or("");
            (memory_store(name), Backend::Memory, url.path())
        }
        "s3" | "s3a" => {
            use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
            let b = AmazonS3Builder::from_env().with_url(url.as_str());
            let b = configure!(b, AmazonS3ConfigKey, url, &settings);
            let found = s3_credentials(|key| b.get_config_value(&key));
            require_credentials(url, &tuning, found, S3_CREDENTIAL_HELP)?;
            (
                Arc::new(b.with_retry(retry).build().map_err(fail)?),
                Backend::S3,
                url.path(),
            )
        }
        "gs" => {
            use object_store::gcp::{GoogleCloudStorageBuilder, GoogleConfigKey};
            let b = GoogleCloudStorageBuilder::from_env().with_url(url.as_str());
            let b = configure!(b, GoogleConfigKey, url, &settings);
            let found = gcs_credentials(|key| b.get_config_value(&key));
            require_credentials(url, &tuning, found, GCS_CREDENTIAL_HELP)?;
            (
                Arc::new(b.with_retry(retry).build().map_err(fail)?),
                Backend::Gcs,
                url.path(),
            )
        }
        "az" | "azure" | "abfs" | "abfss" | "adl" => {
            use object_store::azure::{AzureConfigKey, MicrosoftAzureBuilder};
            let b = MicrosoftAzureBuilder::from_env().with_url(url.as_str());
            let b = configure!(b, AzureConfigKey, url, &settings);
            let found = azure_credentials(|key| b.get_config_value(&key));
            require_credentials(url, &tuning, found, AZURE_CREDENTIAL_HELP)?;
            (
                Arc::new(b.with_retry(retry).build().map_err(fail)?),
                Backend::Azure,
                url.path(),
            )
        }
        "http" | "https" => {
            use object_store::http::HttpBuilder;
            use object_store::ClientConfigKey;
            let base = &url[..url::Position::BeforePath];
            let b = HttpBuilder::new().with_url(base);
            let b = configure!(b, ClientConfigKey, url, &settings);
            (
                Arc::new(b.with_retry(retry).build().map_err(fail)?),
                Backend::Http,
                url.path(),
            )
        }
        other => {
            return Err(Error::input(
                "store location",
                url.as_str(),
                format!("{other}:// is not a remote store scheme"),
            ))
        }
    };
    let prefix = KeyPath::from_url_path(prefix).map_err(|e| {
        Error::input(
            "store location",
            url.as_str(),
            format!("bad key prefix: {e}"),
        )
    })?;
    Ok(Remote {
        store,
        prefix,
        location: url.as_str().trim_end_matches('/').to_string(),
        backend,
        concurrency: tuning.concurrency,
        part_bytes: tuning.part_bytes,
        requests: Default::default(),
    })
}
