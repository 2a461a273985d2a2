//! `ursa tokens create|list|revoke`: API tokens, made in the server's database (the first
//! one cannot come through the API, which it is to open). The same core calls as
//! `POST /v1/tokens`; a running server sees a new token on its next request.

use std::path::PathBuf;
use std::sync::Arc;

use clap::Subcommand;

use super::client::print_table;
use crate::model::Scope;
use crate::service::auth::NewTokenRequest;
use crate::service::{Limits, Ursa};
use crate::store::Location;
use crate::store::blobs::DiskBlobStore;

/// The server's database, named as `ursa serve` names it.
#[derive(Debug, Clone, clap::Args)]
pub struct StoreArgs {
    /// The server's data directory (its SQLite database is DATA_DIR/ursa.db).
    #[arg(long, env = "URSA_DATA_DIR", default_value = "./var")]
    data_dir: PathBuf,
    /// The server's `--database-url`, when it has one (`postgres://...`).
    #[arg(long, env = "URSA_DATABASE_URL", hide_env_values = true)]
    database_url: Option<String>,
}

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
        #[command(flatten)]
        store: StoreArgs,
    },
    /// List the tokens (never their secrets).
    List {
        #[command(flatten)]
        store: StoreArgs,
    },
    /// Revoke a token: requests presenting it fail from now on.
    Revoke {
        /// The token's id (`ursa tokens list`).
        id: String,
        #[command(flatten)]
        store: StoreArgs,
    },
}

fn parse_scope(text: &str) -> Result<Scope, String> {
    Scope::parse(text).ok_or_else(|| format!("'{text}' is not a scope: read, write or admin"))
}

/// A core over the server's database (tokens need no blobs: the data dir's stand in).
async fn core(args: &StoreArgs) -> anyhow::Result<Ursa> {
    let location = Location::parse(args.database_url.as_deref(), &args.data_dir)
        .map_err(anyhow::Error::msg)?;
    let store = crate::store::open(&location).await?;
    let blobs = Arc::new(DiskBlobStore::new(args.data_dir.join("blobs")));
    Ok(Ursa::new(store, blobs, Limits::default()))
}

pub async fn tokens(json: bool, cmd: TokensCommand) -> anyhow::Result<()> {
    match cmd {
        TokensCommand::Create { scope, name, store } => {
            let made = core(&store)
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
        TokensCommand::List { store } => {
            let tokens = core(&store).await?.list_tokens().await?;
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
        TokensCommand::Revoke { id, store } => {
            core(&store).await?.revoke_token(&id).await?;
            if json {
                println!("{}", serde_json::json!({ "revoked": id }));
            } else {
                println!("revoked {id}");
            }
        }
    }
    Ok(())
}
