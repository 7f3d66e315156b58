//! Sites, plans, floors and zones (issue 13, item 3): an admin or analyst describes a site (its
//! floors' heights, a plan image with its scale and origin) and draws zones on it; every stream
//! is checked against every site's zones ([`super::safety`]).
//!
//! A site's coordinates are the map frame the trackers share (the initial positions gateways
//! give are in it), so several sites are parts (buildings) of one incident's map. The plan
//! places the frame on the image: pixel `origin_px` (column, row from the top left) is the
//! origin, a pixel is `scale_m` metres, X runs right and Y up the image.
//!
//! The streams read the zones from memory ([`super::alerts::Alerts::sites`]), reloaded after
//! every change here, on a change announced by another replica, and every
//! [`RELOAD_EVERY`] in case an announcement was lost.

use super::AppState;
use super::error::{ServiceError, ServiceResult};
use super::limits;
use super::safety::SiteZones;
use crate::core::zones::{self, Floor, Zone};
use crate::formats::plan::{self, PlanType};
use crate::storage::{PlanInfo, SiteRow, SiteSettings, ZoneRow};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;
use utoipa::ToSchema;

/// Floors of one site at most.
pub const MAX_FLOORS: usize = 200;
/// Zones of one site at most.
pub const MAX_ZONES: usize = 1000;
/// Metres per pixel at most (a plan at 10 m a pixel is a map of a city, not of a building).
pub const MAX_SCALE_M: f64 = 10.0;
/// The zones are read again this often regardless of announcements.
pub const RELOAD_EVERY: Duration = Duration::from_secs(30);

/// A floor of a site.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FloorSpec {
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub name: String,
    /// Height of the floor's base in the map frame, metres.
    pub base_m: f64,
    /// The floor spans `[base_m, base_m + height_m)`.
    #[schema(exclusive_minimum = 0.0)]
    pub height_m: f64,
}

/// What creates or replaces a site's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SiteRequest {
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub name: String,
    /// At least one; they must not overlap. Zones name a floor by its index here.
    #[schema(min_items = 1, max_items = 200)]
    pub floors: Vec<FloorSpec>,
    /// Metres per plan pixel.
    #[schema(exclusive_minimum = 0.0, maximum = 10.0)]
    pub scale_m: f64,
    /// The plan pixel (column, row from the top left) at the map frame's origin.
    #[schema(min_items = 2, max_items = 2)]
    pub origin_px: [f64; 2],
}

/// A site's plan image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PlanView {
    /// `image/png`, `image/jpeg` or `image/svg+xml`.
    pub media_type: String,
    pub width_px: i64,
    pub height_px: i64,
    /// Where to get it (`GET`).
    pub url: String,
}

/// A zone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ZoneView {
    pub id: i64,
    pub site_id: i64,
    pub name: String,
    /// Index into the site's floors.
    pub floor: i64,
    /// Vertices in order, map metres (the last joins the first).
    pub polygon: Vec<[f64; 2]>,
    pub created_at: i64,
}

/// What creates or replaces a zone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ZoneRequest {
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001F\u007F-\u009F]*[^\s\u0000-\u001F\u007F-\u009F][^\u0000-\u001F\u007F-\u009F]*$"
    )]
    pub name: String,
    #[schema(minimum = 0)]
    pub floor: i64,
    /// 3 to 256 vertices, map metres; the outline must not cross itself.
    #[schema(min_items = 3, max_items = 256)]
    pub polygon: Vec<[f64; 2]>,
}

/// A site with its zones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Site {
    pub id: i64,
    pub name: String,
    pub floors: Vec<FloorSpec>,
    pub plan: Option<PlanView>,
    pub scale_m: f64,
    pub origin_px: [f64; 2],
    pub zones: Vec<ZoneView>,
    pub created_at: i64,
    pub updated_at: i64,
}

fn zone_view(z: ZoneRow) -> ZoneView {
    ZoneView {
        id: z.id,
        site_id: z.site_id,
        name: z.name,
        floor: z.floor,
        polygon: z.polygon,
        created_at: z.created_at,
    }
}

fn site_view(s: SiteRow, zones: Vec<ZoneRow>) -> Site {
    Site {
        plan: s.plan.map(|p| PlanView {
            media_type: p.media_type,
            width_px: p.width,
            height_px: p.height,
            url: format!("/api/v1/sites/{}/plan", s.id),
        }),
        id: s.id,
        name: s.name,
        floors: s
            .floors
            .into_iter()
            .map(|f| FloorSpec {
                name: f.name,
                base_m: f.base_m,
                height_m: f.height_m,
            })
            .collect(),
        scale_m: s.scale_m,
        origin_px: s.origin_px,
        zones: zones.into_iter().map(zone_view).collect(),
        created_at: s.created_at,
        updated_at: s.updated_at,
    }
}

fn zone_error(e: zones::ZoneError) -> ServiceError {
    ServiceError::invalid(e.field, e.message)
}

/// The settings of a request, checked.
fn settings(r: SiteRequest) -> ServiceResult<SiteSettings> {
    limits::check_name("name", &r.name)?;
    if r.floors.is_empty() || r.floors.len() > MAX_FLOORS {
        return Err(ServiceError::invalid(
            "floors",
            format!("needs 1 to {MAX_FLOORS} floors"),
        ));
    }
    for (i, f) in r.floors.iter().enumerate() {
        limits::check_name(&format!("floors[{i}].name"), &f.name)?;
        if f.base_m.abs() > limits::MAX_COORDINATE_M {
            return Err(ServiceError::invalid(
                format!("floors[{i}].base_m"),
                format!("must be within {} m", limits::MAX_COORDINATE_M),
            ));
        }
    }
    let floors: Vec<Floor> = r
        .floors
        .into_iter()
        .map(|f| Floor {
            name: f.name,
            base_m: f.base_m,
            height_m: f.height_m,
        })
        .collect();
    zones::validate_floors(&floors).map_err(zone_error)?;
    if !(r.scale_m.is_finite() && r.scale_m > 0.0 && r.scale_m <= MAX_SCALE_M) {
        return Err(ServiceError::invalid(
            "scale_m",
            format!("metres per pixel: a number above 0, at most {MAX_SCALE_M}"),
        ));
    }
    if let Some(i) = r
        .origin_px
        .iter()
        .position(|v| !v.is_finite() || v.abs() > 1e7)
    {
        return Err(ServiceError::invalid(
            format!("origin_px[{i}]"),
            "a finite pixel coordinate",
        ));
    }
    Ok(SiteSettings {
        name: r.name,
        floors,
        scale_m: r.scale_m,
        origin_px: r.origin_px,
    })
}

/// A zone request, checked against a site with `floors` floors.
fn zone_of(r: &ZoneRequest, floors: usize) -> ServiceResult<()> {
    limits::check_name("name", &r.name)?;
    if let Some(i) = r
        .polygon
        .iter()
        .position(|v| v.iter().any(|c| c.abs() > limits::MAX_COORDINATE_M))
    {
        return Err(ServiceError::invalid(
            format!("polygon[{i}]"),
            format!("coordinates must be within {} m", limits::MAX_COORDINATE_M),
        ));
    }
    let floor = usize::try_from(r.floor).map_err(|_| {
        ServiceError::invalid("floor", "an index into the site's floors (0 or more)")
    })?;
    zones::validate_zone(
        &Zone {
            id: 0,
            name: r.name.clone(),
            floor,
            polygon: r.polygon.clone(),
        },
        floors,
    )
    .map_err(zone_error)
}

/// Reads every site's zones into memory for the streams.
pub async fn load(state: &AppState) -> ServiceResult<()> {
    let sites = state.store.sites().await?;
    let zones = state.store.zones(None).await?;
    let all: Vec<SiteZones> = sites
        .into_iter()
        .map(|s| SiteZones {
            site_id: s.id,
            site: s.name,
            zones: zones
                .iter()
                .filter(|z| z.site_id == s.id)
                .map(|z| Zone {
                    id: z.id,
                    name: z.name.clone(),
                    floor: z.floor as usize,
                    polygon: z.polygon.clone(),
                })
                .collect(),
            floors: s.floors,
        })
        .collect();
    *state.alerts.sites.write().expect("sites lock") = Arc::new(all);
    Ok(())
}

/// After a change: reload here and tell the other replicas.
async fn changed(state: &AppState) -> ServiceResult<()> {
    load(state).await?;
    state.hub.sites_changed();
    Ok(())
}

/// Reloads the zones when another replica changed them, and every [`RELOAD_EVERY`].
pub async fn reload(state: Arc<AppState>, mut stop: tokio::sync::watch::Receiver<bool>) {
    let notify = state.hub.sites_notify();
    loop {
        tokio::select! {
            _ = notify.notified() => {}
            _ = tokio::time::sleep(RELOAD_EVERY) => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        if let Err(e) = load(&state).await {
            tracing::warn!(error = %e, "reading the sites' zones failed");
        }
    }
}

pub async fn create(state: &AppState, r: SiteRequest) -> ServiceResult<Site> {
    let s = settings(r)?;
    let row = state.store.insert_site(&s).await?;
    changed(state).await?;
    Ok(site_view(row, Vec::new()))
}

pub async fn get(state: &AppState, id: i64) -> ServiceResult<Site> {
    let row = state.store.site(id).await?;
    let zones = state.store.zones(Some(id)).await?;
    Ok(site_view(row, zones))
}

pub async fn list(state: &AppState) -> ServiceResult<Vec<Site>> {
    let rows = state.store.sites().await?;
    let zones = state.store.zones(None).await?;
    Ok(rows
        .into_iter()
        .map(|s| {
            let mine = zones
                .iter()
                .filter(|z| z.site_id == s.id)
                .cloned()
                .collect();
            site_view(s, mine)
        })
        .collect())
}

/// Replaces a site's settings; refused when a zone is on a floor the new settings drop.
pub async fn update(state: &AppState, id: i64, r: SiteRequest) -> ServiceResult<Site> {
    let s = settings(r)?;
    let zones = state.store.zones(Some(id)).await?;
    if let Some(z) = zones.iter().find(|z| z.floor as usize >= s.floors.len()) {
        return Err(ServiceError::invalid(
            "floors",
            format!(
                "zone {} ({:?}) is on floor {}: keep that floor or move the zone first",
                z.id, z.name, z.floor
            ),
        ));
    }
    let row = state.store.update_site(id, &s).await?;
    changed(state).await?;
    Ok(site_view(row, zones))
}

/// Deletes a site with its zones; their open zone alerts end.
pub async fn delete(state: &AppState, id: i64) -> ServiceResult<()> {
    let zones = state.store.zones(Some(id)).await?;
    if !state.store.delete_site(id).await? {
        return Err(crate::storage::StoreError::NotFound {
            what: "site",
            id: id.to_string(),
        }
        .into());
    }
    for z in zones {
        super::alerts::end_zone(state, z.id).await?;
    }
    changed(state).await
}

/// Stores a plan image given with its `Content-Type`.
pub async fn set_plan(
    state: &AppState,
    id: i64,
    content_type: Option<&str>,
    bytes: &[u8],
) -> ServiceResult<Site> {
    let Some(kind) = content_type.and_then(PlanType::from_media_type) else {
        return Err(ServiceError::invalid(
            "Content-Type",
            "a plan is image/png, image/jpeg or image/svg+xml",
        ));
    };
    let img = plan::check(kind, bytes).map_err(|e| ServiceError::invalid("body", e.to_string()))?;
    let info = PlanInfo {
        media_type: kind.media_type().into(),
        width: img.width as i64,
        height: img.height as i64,
    };
    let row = state.store.set_site_plan(id, &info, bytes).await?;
    let zones = state.store.zones(Some(id)).await?;
    Ok(site_view(row, zones))
}

/// A site's plan: media type and bytes.
pub async fn plan(state: &AppState, id: i64) -> ServiceResult<(String, Vec<u8>)> {
    Ok(state.store.site_plan(id).await?)
}

async fn floors_of(state: &AppState, site_id: i64) -> ServiceResult<usize> {
    Ok(state.store.site(site_id).await?.floors.len())
}

pub async fn create_zone(
    state: &AppState,
    site_id: i64,
    r: ZoneRequest,
) -> ServiceResult<ZoneView> {
    let floors = floors_of(state, site_id).await?;
    zone_of(&r, floors)?;
    if state.store.zones(Some(site_id)).await?.len() >= MAX_ZONES {
        return Err(ServiceError::Conflict(format!(
            "site {site_id} has {MAX_ZONES} zones, the most a site may have"
        )));
    }
    let z = state
        .store
        .insert_zone(site_id, &r.name, r.floor, &r.polygon)
        .await?;
    changed(state).await?;
    Ok(zone_view(z))
}

pub async fn update_zone(
    state: &AppState,
    site_id: i64,
    zone_id: i64,
    r: ZoneRequest,
) -> ServiceResult<ZoneView> {
    let floors = floors_of(state, site_id).await?;
    zone_of(&r, floors)?;
    let z = state
        .store
        .update_zone(site_id, zone_id, &r.name, r.floor, &r.polygon)
        .await?;
    changed(state).await?;
    Ok(zone_view(z))
}

/// Deletes a zone; its open alerts end.
pub async fn delete_zone(state: &AppState, site_id: i64, zone_id: i64) -> ServiceResult<()> {
    if !state.store.delete_zone(site_id, zone_id).await? {
        return Err(crate::storage::StoreError::NotFound {
            what: "zone",
            id: zone_id.to_string(),
        }
        .into());
    }
    super::alerts::end_zone(state, zone_id).await?;
    changed(state).await
}
