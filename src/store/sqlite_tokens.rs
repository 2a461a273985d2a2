//! SQLite implementation of [`TokenStore`].

use async_trait::async_trait;
use sqlx::Row;

use super::rows::token;
use super::sqlite::SqliteStore;
use super::{StoreError, TokenStore};
use crate::model::ApiToken;

#[async_trait]
impl TokenStore for SqliteStore {
    async fn insert_token(&self, token: &ApiToken, secret_sha256: &str) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO api_tokens (id, name, scope, secret_sha256, created_at) VALUES (?, ?, ?, ?, ?)",
        )
        .bind(&token.id)
        .bind(&token.name)
        .bind(token.scope.as_str())
        .bind(secret_sha256)
        .bind(&token.created_at)
        .execute(&mut *self.write().await?)
        .await?;
        Ok(())
    }

    async fn get_token(&self, id: &str) -> Result<Option<(ApiToken, String)>, StoreError> {
        let row = sqlx::query(
            "SELECT id, name, scope, secret_sha256, created_at FROM api_tokens WHERE id = ?",
        )
        .bind(id)
        .fetch_optional(&mut *self.read().await?)
        .await?;
        row.map(|r| Ok((token(&r)?, r.try_get("secret_sha256")?)))
            .transpose()
    }

    async fn list_tokens(&self) -> Result<Vec<ApiToken>, StoreError> {
        let rows = sqlx::query("SELECT id, name, scope, created_at FROM api_tokens ORDER BY seq")
            .fetch_all(&mut *self.read().await?)
            .await?;
        rows.iter().map(token).collect()
    }

    async fn delete_token(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM api_tokens WHERE id = ?")
            .bind(id)
            .execute(&mut *self.write().await?)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    async fn has_tokens(&self) -> Result<bool, StoreError> {
        let row = sqlx::query("SELECT EXISTS (SELECT 1 FROM api_tokens) AS any")
            .fetch_one(&mut *self.read().await?)
            .await?;
        Ok(row.try_get::<bool, _>("any")?)
    }
}
