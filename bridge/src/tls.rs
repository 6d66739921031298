//! TLS between hosts: zenoh's TLS transport (rustls) with mutual authentication. Host A
//! proves itself to every joining host with a certificate for the name or address the
//! join connects to; each host proves itself to host A with a certificate of the run's
//! certificate authority. [`make_certs`] (`imitate certs`) makes that authority and the
//! hosts' certificates.

use std::path::{Path, PathBuf};

use crate::BridgeError;

/// A host's TLS files: the run's certificate authority (`--tls-ca`), this host's
/// certificate (`--tls-cert`) and its private key (`--tls-key`, owner-only).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tls {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl Tls {
    /// The three files, all or none: `None` for none.
    pub fn from_args(
        ca: Option<&Path>,
        cert: Option<&Path>,
        key: Option<&Path>,
    ) -> Result<Option<Self>, BridgeError> {
        match (ca, cert, key) {
            (None, None, None) => Ok(None),
            (Some(ca), Some(cert), Some(key)) => {
                let tls = Self {
                    ca: absolute(ca)?,
                    cert: absolute(cert)?,
                    key: absolute(key)?,
                };
                tls.check()?;
                Ok(Some(tls))
            }
            _ => Err(BridgeError::Setup(
                "TLS needs all three of --tls-ca, --tls-cert and --tls-key (`imitate certs` \
                 makes them)"
                    .into(),
            )),
        }
    }

    /// Host `host`'s files in a folder [`make_certs`] wrote, checked.
    pub fn of_host(dir: &Path, host: &str) -> Result<Self, BridgeError> {
        let files = |ext: &str| dir.join(format!("{host}.{ext}"));
        let (ca, cert, key) = (dir.join("ca.pem"), files("pem"), files("key"));
        Self::from_args(Some(&ca), Some(&cert), Some(&key)).map(|t| t.expect("all three given"))
    }

    /// The command-line flags that give these files (`--tls-ca FILE ...`).
    pub fn flags(&self) -> Vec<String> {
        [
            ("--tls-ca", &self.ca),
            ("--tls-cert", &self.cert),
            ("--tls-key", &self.key),
        ]
        .into_iter()
        .flat_map(|(flag, f)| [flag.to_owned(), f.display().to_string()])
        .collect()
    }

    /// Refuses files that cannot serve: unreadable, not PEM, a key others can read.
    pub fn check(&self) -> Result<(), BridgeError> {
        for (what, path, label) in [
            ("--tls-ca", &self.ca, "CERTIFICATE"),
            ("--tls-cert", &self.cert, "CERTIFICATE"),
            ("--tls-key", &self.key, "PRIVATE KEY"),
        ] {
            let text = std::fs::read_to_string(path).map_err(|e| {
                BridgeError::Setup(format!("{what} {}: cannot read it: {e}", path.display()))
            })?;
            // A key may be PKCS#8 (`BEGIN PRIVATE KEY`), SEC1 (`BEGIN EC PRIVATE KEY`) or
            // PKCS#1 (`BEGIN RSA PRIVATE KEY`): zenoh reads all three.
            let begins = text
                .lines()
                .any(|l| l.starts_with("-----BEGIN ") && l.ends_with(&format!("{label}-----")));
            if !begins {
                return Err(BridgeError::Setup(format!(
                    "{what} {}: not a PEM file holding a {} (`imitate certs` makes them)",
                    path.display(),
                    label.to_lowercase()
                )));
            }
        }
        crate::owner_only(&self.key, "--tls-key")
    }

    /// zenoh's `transport.link.tls` settings: listening (host A) or connecting.
    pub(crate) fn zenoh(&self, listen: bool) -> serde_json::Value {
        let path = |p: &PathBuf| p.display().to_string();
        if listen {
            serde_json::json!({
                "root_ca_certificate": path(&self.ca),
                "listen_certificate": path(&self.cert),
                "listen_private_key": path(&self.key),
                "enable_mtls": true,
            })
        } else {
            serde_json::json!({
                "root_ca_certificate": path(&self.ca),
                "connect_certificate": path(&self.cert),
                "connect_private_key": path(&self.key),
                "enable_mtls": true,
                "verify_name_on_connect": true,
            })
        }
    }
}

fn absolute(p: &Path) -> Result<PathBuf, BridgeError> {
    p.canonicalize()
        .map_err(|e| BridgeError::Setup(format!("cannot find {}: {e}", p.display())))
}

/// Makes a run's certificates in `dir`: its certificate authority (`ca.pem`, and
/// `ca.key` to make more later), made once, and for each host name or address in
/// `hosts` a certificate and key (`<host>.pem`, `<host>.key`) it proves itself with, as
/// host A to joining hosts (whose `tls/HOST:PORT` must name it) and as a joining host
/// to host A. Keys are owner-only; no existing file is overwritten. The files made.
pub fn make_certs(dir: &Path, hosts: &[String]) -> Result<Vec<PathBuf>, BridgeError> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };
    let err = |what: &str, e: rcgen::Error| BridgeError::Setup(format!("{what}: {e}"));
    if hosts.is_empty() {
        return Err(BridgeError::Setup(
            "name at least one host (--host NAME-OR-ADDRESS): host A's name as the joining \
             hosts connect to it, and each joining host's"
                .into(),
        ));
    }
    for h in hosts {
        let ok = !h.is_empty()
            && h.len() <= 253
            && h.chars()
                .all(|c| c.is_ascii_alphanumeric() || ".-:_".contains(c));
        if !ok {
            return Err(BridgeError::Setup(format!(
                "--host {h:?}: a host name or an IP address"
            )));
        }
    }
    std::fs::create_dir_all(dir)
        .map_err(|e| BridgeError::Setup(format!("cannot create {}: {e}", dir.display())))?;
    let (ca_pem, ca_key) = (dir.join("ca.pem"), dir.join("ca.key"));
    // Valid from the start of last year (this year's estimate may be a day off) for ten
    // years.
    let year = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(2026, |d| 1970 + (d.as_secs() / 31_556_952) as i32);
    let (now, later) = (
        rcgen::date_time_ymd(year - 1, 1, 1),
        rcgen::date_time_ymd(year + 10, 1, 1),
    );
    let mut made = Vec::new();
    let issuer = if ca_pem.exists() && ca_key.exists() {
        let key = KeyPair::from_pem(&read(&ca_key)?).map_err(|e| err("ca.key", e))?;
        Issuer::from_ca_cert_pem(&read(&ca_pem)?, key).map_err(|e| err("ca.pem", e))?
    } else {
        let mut params = CertificateParams::new(Vec::<String>::new())
            .map_err(|e| err("the certificate authority", e))?;
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params
            .distinguished_name
            .push(DnType::CommonName, "imitate run certificate authority");
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        (params.not_before, params.not_after) = (now, later);
        let key = KeyPair::generate().map_err(|e| err("a key", e))?;
        let cert = params
            .self_signed(&key)
            .map_err(|e| err("the certificate authority", e))?;
        crate::write_owner_only(&ca_key, key.serialize_pem().trim_end())?;
        write_new(&ca_pem, &cert.pem())?;
        made.extend([ca_pem.clone(), ca_key.clone()]);
        Issuer::new(params, key)
    };
    for h in hosts {
        let (pem, key_path) = (dir.join(format!("{h}.pem")), dir.join(format!("{h}.key")));
        let mut params =
            CertificateParams::new(vec![h.clone()]).map_err(|e| err(&format!("--host {h}"), e))?;
        params
            .distinguished_name
            .push(DnType::CommonName, h.as_str());
        params.use_authority_key_identifier_extension = true;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        (params.not_before, params.not_after) = (now, later);
        let key = KeyPair::generate().map_err(|e| err("a key", e))?;
        let cert = params
            .signed_by(&key, &issuer)
            .map_err(|e| err(&format!("--host {h}"), e))?;
        write_new(&pem, &cert.pem())?;
        crate::write_owner_only(&key_path, key.serialize_pem().trim_end())?;
        made.extend([pem, key_path]);
    }
    Ok(made)
}

fn read(path: &Path) -> Result<String, BridgeError> {
    std::fs::read_to_string(path)
        .map_err(|e| BridgeError::Setup(format!("cannot read {}: {e}", path.display())))
}

fn write_new(path: &Path, text: &str) -> Result<(), BridgeError> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| BridgeError::Setup(format!("cannot create {}: {e}", path.display())))?;
    f.write_all(text.as_bytes())
        .map_err(|e| BridgeError::Setup(format!("cannot write {}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A key in any of the PEM forms zenoh reads passes the check (PKCS#8, SEC1, PKCS#1);
    /// a file that holds no private key does not.
    #[test]
    fn a_private_key_of_any_pem_form_passes_and_a_public_key_does_not() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("imitate-tls-pem-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cert = dir.join("c.pem");
        std::fs::write(&cert, "-----BEGIN CERTIFICATE-----\nAA==\n").unwrap();
        let tls = |key_text: &str| {
            let key = dir.join("k.key");
            std::fs::write(&key, key_text).unwrap();
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
            Tls {
                ca: cert.clone(),
                cert: cert.clone(),
                key,
            }
            .check()
        };
        for label in ["PRIVATE KEY", "EC PRIVATE KEY", "RSA PRIVATE KEY"] {
            assert!(
                tls(&format!("-----BEGIN {label}-----\nAA==\n")).is_ok(),
                "{label}"
            );
        }
        let e = tls("-----BEGIN PUBLIC KEY-----\nAA==\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a PEM file holding a private key"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
