//! Stored sites and zones (`migrations/sqlite/0007_alerts.sql`): a site's floors, its plan image
//! with scale and origin, and the zones drawn on it.

use super::{Result, Store, StoreError, json_col, not_found, now_ms, on_pool};
use crate::core::zones::Floor;

/// A site without its plan's bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct SiteRow {
    pub id: i64,
    pub name: String,
    pub floors: Vec<Floor>,
    /// The plan's media type and size in pixels, once one was uploaded.
    pub plan: Option<PlanInfo>,
    /// Metres per plan pixel.
    pub scale_m: f64,
    /// The plan pixel (column, row from the top left) at the map frame's origin.
    pub origin_px: [f64; 2],
    pub created_at: i64,
    pub updated_at: i64,
}

/// A plan image's type and size.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanInfo {
    pub media_type: String,
    pub width: i64,
    pub height: i64,
}

/// A site's settings (new, or replacing the old).
#[derive(Clone, Debug, PartialEq)]
pub struct SiteSettings {
    pub name: String,
    pub floors: Vec<Floor>,
    pub scale_m: f64,
    pub origin_px: [f64; 2],
}

/// A zone as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct ZoneRow {
    pub id: i64,
    pub site_id: i64,
    pub name: String,
    pub floor: i64,
    pub polygon: Vec<[f64; 2]>,
    pub created_at: i64,
}

const SITE_COLS: &str = "id, name, floors, plan_type, plan_width, plan_height, scale_m, \
     origin_px, origin_py, created_at, updated_at";
const ZONE_COLS: &str = "id, site_id, name, floor, polygon, created_at";

#[derive(sqlx::FromRow)]
struct SiteRecord {
    id: i64,
    name: String,
    floors: String,
    plan_type: Option<String>,
    plan_width: Option<i64>,
    plan_height: Option<i64>,
    scale_m: f64,
    origin_px: f64,
    origin_py: f64,
    created_at: i64,
    updated_at: i64,
}

impl TryFrom<SiteRecord> for SiteRow {
    type Error = StoreError;
    fn try_from(r: SiteRecord) -> Result<SiteRow> {
        Ok(SiteRow {
            id: r.id,
            name: r.name,
            floors: serde_json::from_value(json_col(&r.floors)?)?,
            plan: match (r.plan_type, r.plan_width, r.plan_height) {
                (Some(media_type), Some(width), Some(height)) => Some(PlanInfo {
                    media_type,
                    width,
                    height,
                }),
                _ => None,
            },
            scale_m: r.scale_m,
            origin_px: [r.origin_px, r.origin_py],
            created_at: r.created_at,
            updated_at: r.updated_at,
        })
    }
}

#[derive(sqlx::FromRow)]
struct ZoneRecord {
    id: i64,
    site_id: i64,
    name: String,
    floor: i64,
    polygon: String,
    created_at: i64,
}

impl TryFrom<ZoneRecord> for ZoneRow {
    type Error = StoreError;
    fn try_from(r: ZoneRecord) -> Result<ZoneRow> {
        Ok(ZoneRow {
            id: r.id,
            site_id: r.site_id,
            name: r.name,
            floor: r.floor,
            polygon: serde_json::from_value(json_col(&r.polygon)?)?,
            created_at: r.created_at,
        })
    }
}

/// A unique-name violation as a conflict naming the site.
fn name_taken(e: sqlx::Error, name: &str) -> StoreError {
    match &e {
        sqlx::Error::Database(d) if d.is_unique_violation() => {
            StoreError::Conflict(format!("a site named {name:?} exists"))
        }
        _ => StoreError::Db(e),
    }
}

impl Store {
    /// Creates a site (without a plan).
    pub async fn insert_site(&self, s: &SiteSettings) -> Result<SiteRow> {
        let floors = serde_json::to_string(&s.floors)?;
        let now = now_ms();
        let id: i64 = on_pool!(self, p => sqlx::query_scalar(
            "INSERT INTO sites (name, floors, scale_m, origin_px, origin_py, created_at, \
             updated_at) VALUES ($1, $2, $3, $4, $5, $6, $6) RETURNING id",
        )
        .bind(&s.name)
        .bind(&floors)
        .bind(s.scale_m)
        .bind(s.origin_px[0])
        .bind(s.origin_px[1])
        .bind(now)
        .fetch_one(p)
        .await)
        .map_err(|e| name_taken(e, &s.name))?;
        self.site(id).await
    }

    /// Replaces a site's settings (its plan and zones stay).
    pub async fn update_site(&self, id: i64, s: &SiteSettings) -> Result<SiteRow> {
        let floors = serde_json::to_string(&s.floors)?;
        let n = on_pool!(self, p => sqlx::query(
            "UPDATE sites SET name = $2, floors = $3, scale_m = $4, origin_px = $5, \
             origin_py = $6, updated_at = $7 WHERE id = $1",
        )
        .bind(id)
        .bind(&s.name)
        .bind(&floors)
        .bind(s.scale_m)
        .bind(s.origin_px[0])
        .bind(s.origin_px[1])
        .bind(now_ms())
        .execute(p)
        .await
        .map(|r| r.rows_affected()))
        .map_err(|e| name_taken(e, &s.name))?;
        if n == 0 {
            return Err(not_found("site", id));
        }
        self.site(id).await
    }

    /// Stores a site's plan image (replacing the one before).
    pub async fn set_site_plan(&self, id: i64, plan: &PlanInfo, bytes: &[u8]) -> Result<SiteRow> {
        let n = on_pool!(self, p => sqlx::query(
            "UPDATE sites SET plan_type = $2, plan = $3, plan_width = $4, plan_height = $5, \
             updated_at = $6 WHERE id = $1",
        )
        .bind(id)
        .bind(&plan.media_type)
        .bind(bytes)
        .bind(plan.width)
        .bind(plan.height)
        .bind(now_ms())
        .execute(p)
        .await
        .map(|r| r.rows_affected()))?;
        if n == 0 {
            return Err(not_found("site", id));
        }
        self.site(id).await
    }

    /// A site's plan: its media type and bytes.
    pub async fn site_plan(&self, id: i64) -> Result<(String, Vec<u8>)> {
        let r: Option<(Option<String>, Option<Vec<u8>>)> = on_pool!(self, p => sqlx::query_as(
            "SELECT plan_type, plan FROM sites WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(p)
        .await)?;
        match r {
            None => Err(not_found("site", id)),
            Some((Some(t), Some(b))) => Ok((t, b)),
            Some(_) => Err(not_found("plan of site", id)),
        }
    }

    pub async fn site(&self, id: i64) -> Result<SiteRow> {
        let r: Option<SiteRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {SITE_COLS} FROM sites WHERE id = $1"
        )))
        .bind(id)
        .fetch_optional(p)
        .await)?;
        r.ok_or_else(|| not_found("site", id))?.try_into()
    }

    /// Every site, by id.
    pub async fn sites(&self) -> Result<Vec<SiteRow>> {
        let rs: Vec<SiteRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {SITE_COLS} FROM sites ORDER BY id"
        )))
        .fetch_all(p)
        .await)?;
        rs.into_iter().map(SiteRow::try_from).collect()
    }

    /// Deletes a site with its zones; false when there was none.
    pub async fn delete_site(&self, id: i64) -> Result<bool> {
        let n = on_pool!(self, p => sqlx::query("DELETE FROM sites WHERE id = $1")
            .bind(id)
            .execute(p)
            .await
            .map(|r| r.rows_affected()))?;
        Ok(n > 0)
    }

    /// Adds a zone to a site.
    pub async fn insert_zone(
        &self,
        site_id: i64,
        name: &str,
        floor: i64,
        polygon: &[[f64; 2]],
    ) -> Result<ZoneRow> {
        self.site(site_id).await?;
        let poly = serde_json::to_string(polygon)?;
        let r: ZoneRecord = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "INSERT INTO zones (site_id, name, floor, polygon, created_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING {ZONE_COLS}"
        )))
        .bind(site_id)
        .bind(name)
        .bind(floor)
        .bind(&poly)
        .bind(now_ms())
        .fetch_one(p)
        .await)?;
        r.try_into()
    }

    /// Replaces a zone's name, floor and outline.
    pub async fn update_zone(
        &self,
        site_id: i64,
        zone_id: i64,
        name: &str,
        floor: i64,
        polygon: &[[f64; 2]],
    ) -> Result<ZoneRow> {
        let poly = serde_json::to_string(polygon)?;
        let r: Option<ZoneRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE zones SET name = $3, floor = $4, polygon = $5 \
             WHERE id = $2 AND site_id = $1 RETURNING {ZONE_COLS}"
        )))
        .bind(site_id)
        .bind(zone_id)
        .bind(name)
        .bind(floor)
        .bind(&poly)
        .fetch_optional(p)
        .await)?;
        r.ok_or_else(|| not_found("zone", zone_id))?.try_into()
    }

    /// Deletes a zone; false when the site has no such zone.
    pub async fn delete_zone(&self, site_id: i64, zone_id: i64) -> Result<bool> {
        let n = on_pool!(self, p => sqlx::query("DELETE FROM zones WHERE id = $2 AND site_id = $1")
            .bind(site_id)
            .bind(zone_id)
            .execute(p)
            .await
            .map(|r| r.rows_affected()))?;
        Ok(n > 0)
    }

    /// The zones of a site (`None`: of every site), by id.
    pub async fn zones(&self, site_id: Option<i64>) -> Result<Vec<ZoneRow>> {
        let rs: Vec<ZoneRecord> = on_pool!(self, p => sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {ZONE_COLS} FROM zones WHERE (CAST($1 AS BIGINT) IS NULL OR site_id = $1) \
             ORDER BY id"
        )))
        .bind(site_id)
        .fetch_all(p)
        .await)?;
        rs.into_iter().map(ZoneRow::try_from).collect()
    }
}
