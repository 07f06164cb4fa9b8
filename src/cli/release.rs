//! `litevla release keygen`: an ed25519 key pair for signing release records.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct ReleaseArgs {
    #[command(subcommand)]
    pub command: ReleaseCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ReleaseCommand {
    /// Write an ed25519 key pair: PREFIX.pem (private, PKCS#8 PEM, mode 0600) and
    /// PREFIX.pub.pem (public, SubjectPublicKeyInfo PEM); the formats OpenSSL uses.
    Keygen {
        /// Path prefix of the two files.
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(a: ReleaseArgs) -> Result<ExitCode> {
    match a.command {
        ReleaseCommand::Keygen { out } => {
            let with = |ext: &str| {
                let mut p = out.clone().into_os_string();
                p.push(ext);
                PathBuf::from(p)
            };
            let (private, public) = (with(".pem"), with(".pub.pem"));
            crate::release::sign::keygen(&private, &public)?;
            println!(
                "private key {} (keep it secret; `validate --sign-key`)\npublic key {} \
                 (`verify --public-key`, `run --public-key`)",
                private.display(),
                public.display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
