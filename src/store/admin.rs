//! Databases made and dropped on a PostgreSQL server, for the benchmarks that measure each
//! path on a database of its own.

use anyhow::Context;

use super::DatabaseUrl;

/// A database made on a PostgreSQL server for one measurement, dropped by [`drop`](Self::drop).
pub struct ScratchDatabase {
    admin: sqlx::PgPool,
    name: String,
    /// Where it is.
    pub url: DatabaseUrl,
}

impl ScratchDatabase {
    /// Makes the database `name` on the server of `server_url` (whose user needs CREATEDB).
    pub async fn create(server_url: &str, name: &str) -> anyhow::Result<Self> {
        let shown = DatabaseUrl::Postgres(server_url.to_string()).redacted();
        anyhow::ensure!(
            name.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'),
            "a scratch database name is lowercase letters, digits and _, not {name:?}"
        );
        let admin = sqlx::PgPool::connect(server_url)
            .await
            .with_context(|| format!("connecting to {shown}"))?;
        sqlx::query(&format!("CREATE DATABASE {name}"))
            .execute(&admin)
            .await
            .with_context(|| format!("creating a scratch database on {shown} (needs CREATEDB)"))?;
        let mut parsed = url::Url::parse(server_url).context("a PostgreSQL URL")?;
        parsed.set_path(name);
        Ok(ScratchDatabase {
            admin,
            name: name.to_string(),
            url: DatabaseUrl::Postgres(parsed.to_string()),
        })
    }

    /// Drops it, closing whatever is still connected to it.
    pub async fn drop(self) -> anyhow::Result<()> {
        sqlx::query(&format!(
            "DROP DATABASE IF EXISTS {} WITH (FORCE)",
            self.name
        ))
        .execute(&self.admin)
        .await
        .with_context(|| format!("dropping the scratch database {}", self.name))?;
        self.admin.close().await;
        Ok(())
    }
}

/// The bytes the `steps` table of the PostgreSQL database at `url` takes, its indexes and
/// TOAST included (`pg_total_relation_size`).
pub async fn steps_table_bytes(url: &str) -> anyhow::Result<i64> {
    let pool = sqlx::PgPool::connect(url).await.with_context(|| {
        format!(
            "connecting to {}",
            DatabaseUrl::Postgres(url.into()).redacted()
        )
    })?;
    let bytes: i64 = sqlx::query_scalar("SELECT pg_total_relation_size('steps')")
        .fetch_one(&pool)
        .await?;
    pool.close().await;
    Ok(bytes)
}
