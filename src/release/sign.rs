//! Optional ed25519 signatures of a release record (ed25519-dalek). Keys are PEM files in the
//! standard encodings OpenSSL reads and writes: the private key PKCS#8 (`openssl genpkey
//! -algorithm ed25519`), the public key SubjectPublicKeyInfo (`openssl pkey -pubout`). The
//! signature is the raw 64 bytes over the record file's exact bytes, in `FILE.sig`
//! (`openssl pkeyutl -verify -pubin -inkey PUB -rawin -in FILE -sigfile FILE.sig` checks it).

use crate::{Error, Result};
use ed25519_dalek::pkcs8::spki::der::pem::LineEnding;
use ed25519_dalek::pkcs8::{DecodePrivateKey, DecodePublicKey, EncodePrivateKey, EncodePublicKey};
use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where the signature of `record` lives: `record` + `.sig`.
pub fn sig_path(record: &Path) -> PathBuf {
    let mut p = record.as_os_str().to_owned();
    p.push(".sig");
    PathBuf::from(p)
}

fn bad_key(path: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    Error::Config {
        path: path.display().to_string(),
        msg: format!("not an ed25519 {what} PEM file: {e}"),
    }
}

/// A new key pair from the OS's random source: the private key at `private` (mode 0600) and
/// the public key at `public`. Refuses to overwrite either.
pub fn keygen(private: &Path, public: &Path) -> Result<()> {
    use rand::TryRngCore;
    let mut seed = [0u8; 32];
    rand::rngs::OsRng
        .try_fill_bytes(&mut seed)
        .map_err(|e| Error::Invalid(format!("the OS random source failed: {e}")))?;
    let key = SigningKey::from_bytes(&seed);
    // PKCS#8 v1 (no embedded public key), as OpenSSL writes it: OpenSSL 3.0 cannot read the
    // v2 form ed25519-dalek writes by default.
    let v1 = ed25519_dalek::pkcs8::KeypairBytes {
        secret_key: key.to_bytes(),
        public_key: None,
    };
    let pem = v1
        .to_pkcs8_pem(LineEnding::LF)
        .map_err(|e| Error::Invalid(format!("encoding the private key: {e}")))?;
    let public_pem = key
        .verifying_key()
        .to_public_key_pem(LineEnding::LF)
        .map_err(|e| Error::Invalid(format!("encoding the public key: {e}")))?;
    for p in [private, public] {
        if p.exists() {
            return Err(Error::Invalid(format!(
                "{} exists; refusing to overwrite a key",
                p.display()
            )));
        }
    }
    write_new(private, pem.as_bytes(), 0o600)?;
    write_new(public, public_pem.as_bytes(), 0o644)
}

fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<()> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, mode);
    #[cfg(not(unix))]
    let _ = mode;
    let mut f = o.open(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(|e| Error::io(path, e))
}

pub fn load_signing_key(path: &Path) -> Result<SigningKey> {
    SigningKey::from_pkcs8_pem(&crate::fsutil::read_text(path)?)
        .map_err(|e| bad_key(path, "private (PKCS#8)", e))
}

pub fn load_verifying_key(path: &Path) -> Result<VerifyingKey> {
    parse_verifying_key(&crate::fsutil::read_text(path)?, path)
}

/// A public key from the PEM text of the file at `origin` (named in the error).
pub fn parse_verifying_key(pem: &str, origin: &Path) -> Result<VerifyingKey> {
    VerifyingKey::from_public_key_pem(pem)
        .map_err(|e| bad_key(origin, "public (SubjectPublicKeyInfo)", e))
}

/// Signs the bytes of `record` and writes the signature to [`sig_path`]; returns that path.
pub fn sign_file(record: &Path, key: &SigningKey) -> Result<PathBuf> {
    let bytes = std::fs::read(record).map_err(|e| Error::io(record, e))?;
    let sig = key.sign(&bytes);
    let path = sig_path(record);
    crate::fsutil::write_atomic(&path, &sig.to_bytes())?;
    Ok(path)
}

/// Checks that [`sig_path`]`(record)` holds `key`'s signature over `bytes` (the record's
/// contents, read once by the caller so that the bytes checked are the bytes it parses): an
/// error naming the record or the signature file when it is missing, malformed, or not over
/// these bytes by this key.
pub fn verify_bytes(record: &Path, bytes: &[u8], key: &VerifyingKey) -> Result<()> {
    let path = sig_path(record);
    let sig = std::fs::read(&path).map_err(|e| match e.kind() {
        // A record asked to be signed that has no signature is judged unsigned, like a bad one.
        std::io::ErrorKind::NotFound => Error::Integrity {
            path: path.display().to_string(),
            msg: "no signature: the record is unsigned, or its .sig was not shipped beside it"
                .into(),
        },
        _ => Error::io(&path, e),
    })?;
    check_signature(bytes, &sig, key, record, &path)
}

/// `sig` (the raw 64 bytes of the file at `sig_origin`) is `key`'s signature over `bytes`
/// (the record at `origin`); else an error naming the file at fault.
pub fn check_signature(
    bytes: &[u8],
    sig: &[u8],
    key: &VerifyingKey,
    origin: &Path,
    sig_origin: &Path,
) -> Result<()> {
    let sig: [u8; 64] = sig.try_into().map_err(|_| Error::Integrity {
        path: sig_origin.display().to_string(),
        msg: format!("{} bytes; an ed25519 signature is 64 raw bytes", sig.len()),
    })?;
    key.verify_strict(bytes, &Signature::from_bytes(&sig))
        .map_err(|_| Error::Integrity {
            path: origin.display().to_string(),
            msg: format!(
                "the signature {} does not match this record under the given public key: the \
                 record was changed after signing, or signed with another key",
                sig_origin.display()
            ),
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The record file's signature, checked over the file as it is now.
    pub(crate) fn verify_file(record: &Path, key: &VerifyingKey) -> Result<()> {
        verify_bytes(record, &std::fs::read(record).unwrap(), key)
    }

    #[test]
    fn sign_verify_round_trip_and_tampering() {
        let dir = tempfile::tempdir().unwrap();
        let (k, p, r) = (
            dir.path().join("k.pem"),
            dir.path().join("k.pub.pem"),
            dir.path().join("release.json"),
        );
        keygen(&k, &p).unwrap();
        assert!(keygen(&k, &p).unwrap_err().to_string().contains("refusing"));
        std::fs::write(&r, b"{\"verdict\": \"pass\"}\n").unwrap();
        let sig = sign_file(&r, &load_signing_key(&k).unwrap()).unwrap();
        let public = load_verifying_key(&p).unwrap();
        verify_file(&r, &public).unwrap();
        // The record changed after signing.
        std::fs::write(&r, b"{\"verdict\": \"pasS\"}\n").unwrap();
        let e = verify_file(&r, &public).unwrap_err().to_string();
        assert!(e.starts_with(&r.display().to_string()), "{e}");
        // Another key.
        std::fs::write(&r, b"{\"verdict\": \"pass\"}\n").unwrap();
        let (k2, p2) = (dir.path().join("k2.pem"), dir.path().join("k2.pub.pem"));
        keygen(&k2, &p2).unwrap();
        assert!(verify_file(&r, &load_verifying_key(&p2).unwrap()).is_err());
        // A truncated signature names the signature file.
        std::fs::write(&sig, [0u8; 10]).unwrap();
        let e = verify_file(&r, &public).unwrap_err().to_string();
        assert!(
            e.contains("release.json.sig") && e.contains("64 raw bytes"),
            "{e}"
        );
        // A private key where a public one belongs names the file.
        let e = load_verifying_key(&k).unwrap_err().to_string();
        assert!(e.starts_with(&k.display().to_string()), "{e}");
    }

    /// OpenSSL as the independent reference: its key verifies our signature format, and our
    /// keys load in it (skipped when no `openssl` binary is on PATH).
    #[test]
    fn openssl_reads_our_keys_and_signatures() {
        let Ok(v) = std::process::Command::new("openssl")
            .arg("version")
            .output()
        else {
            eprintln!("openssl interop skipped: no openssl on PATH");
            return;
        };
        assert!(v.status.success());
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let ossl = |args: &[&str]| {
            let o = std::process::Command::new("openssl")
                .args(args)
                .current_dir(d)
                .output()
                .unwrap();
            (
                o.status.success(),
                String::from_utf8_lossy(&o.stderr).into_owned(),
            )
        };
        std::fs::write(d.join("release.json"), b"{}\n").unwrap();
        // OpenSSL's key, our signature, OpenSSL's verification.
        assert!(ossl(&["genpkey", "-algorithm", "ed25519", "-out", "o.pem"]).0);
        assert!(ossl(&["pkey", "-in", "o.pem", "-pubout", "-out", "o.pub.pem"]).0);
        sign_file(
            &d.join("release.json"),
            &load_signing_key(&d.join("o.pem")).unwrap(),
        )
        .unwrap();
        let check = [
            "pkeyutl",
            "-verify",
            "-pubin",
            "-inkey",
            "o.pub.pem",
            "-rawin",
            "-in",
            "release.json",
            "-sigfile",
            "release.json.sig",
        ];
        let (ok, err) = ossl(&check);
        assert!(ok, "{err}");
        verify_file(
            &d.join("release.json"),
            &load_verifying_key(&d.join("o.pub.pem")).unwrap(),
        )
        .unwrap();
        // Our keys in OpenSSL: it derives the same public key from our private key.
        keygen(&d.join("k.pem"), &d.join("k.pub.pem")).unwrap();
        assert!(ossl(&["pkey", "-in", "k.pem", "-pubout", "-out", "derived.pem"]).0);
        assert_eq!(
            std::fs::read_to_string(d.join("derived.pem")).unwrap(),
            std::fs::read_to_string(d.join("k.pub.pem")).unwrap()
        );
        // And OpenSSL's signature verifies with ours.
        assert!(
            ossl(&[
                "pkeyutl",
                "-sign",
                "-inkey",
                "k.pem",
                "-rawin",
                "-in",
                "release.json",
                "-out",
                "release.json.sig"
            ])
            .0
        );
        verify_file(
            &d.join("release.json"),
            &load_verifying_key(&d.join("k.pub.pem")).unwrap(),
        )
        .unwrap();
    }
}
