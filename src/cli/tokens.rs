//! `ursa tokens create|list|revoke`: API tokens, made in the server's data directory (the
//! first one cannot come through the API, which it is to open). The same core calls as
//! `POST /v1/tokens`; a running server sees a new token on its next request.

use std::path::PathBuf;
use std::sync::Arc;

use clap::Subcommand;

use super::client::print_table;
use crate::model::Scope;
use crate::service::auth::NewTokenRequest;
use crate::service::{Limits, Ursa};
use crate::store::blobs::DiskBlobStore;
use crate::store::sqlite::SqliteStore;

#[derive(Debug, Subcommand)]
pub enum TokensCommand {
    /// Make a token and print it (once: only its hash is kept).
    Create {
        /// read, write (create and run) or admin (delete, tokens).
        #[arg(long, value_parser = parse_scope)]
        scope: Scope,
        /// Who holds it (`cell-3`).
        #[arg(long)]
        name: String,
        /// The server's data directory.
        #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
        data_dir: PathBuf,
    },
    /// List the tokens (never their secrets).
    List {
        /// The server's data directory.
        #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
        data_dir: PathBuf,
    },
    /// Revoke a token: requests presenting it fail from now on.
    Revoke {
        /// The token's id (`ursa tokens list`).
        id: String,
        /// The server's data directory.
        #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
        data_dir: PathBuf,
    },
}

fn parse_scope(text: &str) -> Result<Scope, String> {
    Scope::parse(text).ok_or_else(|| format!("'{text}' is not a scope: read, write or admin"))
}

async fn core(data_dir: &std::path::Path) -> anyhow::Result<Ursa> {
    std::fs::create_dir_all(data_dir)?;
    let store = Arc::new(SqliteStore::open(&data_dir.join("ursa.db")).await?);
    let blobs = Arc::new(DiskBlobStore::new(data_dir.join("blobs")));
    Ok(Ursa::new(store, blobs, Limits::default()))
}

pub async fn tokens(json: bool, cmd: TokensCommand) -> anyhow::Result<()> {
    match cmd {
        TokensCommand::Create {
            scope,
            name,
            data_dir,
        } => {
            let made = core(&data_dir)
                .await?
                .create_token(NewTokenRequest { name, scope })
                .await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&made)?);
            } else {
                eprintln!(
                    "token {} ({}, scope {}): shown once, keep it",
                    made.info.id,
                    made.info.name,
                    made.info.scope.as_str()
                );
                println!("{}", made.token);
            }
        }
        TokensCommand::List { data_dir } => {
            let tokens = core(&data_dir).await?.list_tokens().await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&tokens)?);
            } else {
                let rows = tokens
                    .iter()
                    .map(|t| {
                        vec![
                            t.id.clone(),
                            t.name.clone(),
                            t.scope.as_str().to_string(),
                            t.created_at.clone(),
                        ]
                    })
                    .collect();
                print_table(&["id", "name", "scope", "created"], rows);
            }
        }
        TokensCommand::Revoke { id, data_dir } => {
            core(&data_dir).await?.revoke_token(&id).await?;
            if json {
                println!("{}", serde_json::json!({ "revoked": id }));
            } else {
                println!("revoked {id}");
            }
        }
    }
    Ok(())
}
