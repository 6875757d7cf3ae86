//! Throw-away PostgreSQL databases for tests: each run creates its own uniquely named database on a server
//! (given by a URL whose role may create databases, e.g. the one `scripts/postgres-test-db.sh` prints) and
//! drops it at the end, so reruns and concurrent runs do not see each other's records.

use crate::{redact_url, ResultsError};
use sqlx::postgres::PgConnectOptions;
use sqlx::Connection;
use std::str::FromStr;

/// A database created for one test; `url` opens it. Call `drop` at the end (it is not dropped on its own:
/// dropping needs the server, which `Drop` cannot wait for).
pub struct ScratchDatabase {
    /// `postgres://...` of the new database (password included, for `Store::open` and `--database`).
    pub url: String,
    pub name: String,
    server: PgConnectOptions,
    server_url: String,
}

/// `url` with its database (the path) replaced by `name`, query kept.
fn with_database(url: &str, name: &str) -> Option<String> {
    let start = url.find("://")? + 3;
    let authority_end = url[start..].find(['/', '?']).map_or(url.len(), |i| start + i);
    let query = url[authority_end..].find('?').map_or("", |i| &url[authority_end + i..]);
    Some(format!("{}/{name}{query}", &url[..authority_end]))
}

impl ScratchDatabase {
    /// Creates `<prefix>_<pid>_<nanoseconds>` on the server of `server_url`.
    pub async fn create(server_url: &str, prefix: &str) -> Result<ScratchDatabase, ResultsError> {
        let redacted = redact_url(server_url);
        let server = PgConnectOptions::from_str(server_url).map_err(|e| crate::malformed_postgres_url(&redacted, e))?;
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_nanos();
        let prefix: String = prefix
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() {
                    c.to_ascii_lowercase()
                } else {
                    '_'
                }
            })
            .collect();
        let name = format!("{prefix}_{}_{nanos}", std::process::id());
        let url = with_database(server_url, &name).ok_or_else(|| ResultsError::BadUrl {
            url: redacted.clone(),
            reason: "no scheme://".into(),
            source: None,
        })?;
        let db = ScratchDatabase {
            url,
            name,
            server,
            server_url: redacted,
        };
        db.execute(&format!("CREATE DATABASE \"{}\"", db.name)).await?;
        Ok(db)
    }

    async fn execute(&self, sql: &str) -> Result<(), ResultsError> {
        let mut conn = crate::connect(&self.server, &self.server_url).await?;
        let r = sqlx::raw_sql(sql)
            .execute(&mut conn)
            .await
            .map_err(|e| ResultsError::Query {
                url: self.server_url.clone(),
                what: "creating or dropping a scratch database",
                source: crate::DbError::Sqlx(e),
            });
        let _ = conn.close().await;
        r.map(|_| ())
    }

    /// Drops the database, closing whatever connections are still open on it.
    pub async fn drop(self) -> Result<(), ResultsError> {
        self.execute(&format!("DROP DATABASE IF EXISTS \"{}\" WITH (FORCE)", self.name))
            .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_database_is_replaced_in_the_url() {
        assert_eq!(
            with_database("postgres://u:p@h:5/base", "n").unwrap(),
            "postgres://u:p@h:5/n"
        );
        assert_eq!(
            with_database("postgres://u:p@h/base?sslmode=disable", "n").unwrap(),
            "postgres://u:p@h/n?sslmode=disable"
        );
        assert_eq!(with_database("postgres://h", "n").unwrap(), "postgres://h/n");
        assert_eq!(with_database("postgres://h?x=1", "n").unwrap(), "postgres://h/n?x=1");
    }
}
