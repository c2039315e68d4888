//! The HTTP API: one router per resource, merged here, with the OpenAPI document.

pub mod admin_token;
pub mod auth;
pub mod auth_failures;
pub mod body;
pub mod calibrations;
pub mod decode;
pub mod error;
pub mod events;
pub mod headers;
pub mod limits;
pub mod live;
pub mod maps;
pub mod recordings;
pub mod results;
pub mod room_shares;
pub mod rooms;
pub mod scans;
pub mod service;
pub mod sessions;
pub mod summary;
pub mod tokens;
pub mod webhooks;
pub mod zones;

use std::ops::Deref;
use std::sync::Arc;

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::StatusCode;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use utoipa::OpenApi;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa_axum::router::OpenApiRouter;
use utoipa_swagger_ui::SwaggerUi;

use crate::config::Config;
use crate::metrics::{Metrics, RequestLabels};
use crate::session::Sessions;
use crate::store::Store;
use error::{ApiError, problem_response};

/// Everything a handler needs; cheap to clone.
#[derive(Clone)]
pub struct AppState(Arc<App>);

pub struct App {
    pub store: Store,
    pub config: Config,
    pub sessions: Sessions,
    pub metrics: Metrics,
    /// SHA-256 of the admin token.
    pub admin_hash: [u8; 32],
    /// Per-token and server-wide request limits.
    pub limits: limits::Limits,
    /// The k-means maps last computed.
    pub kmeans_cache: maps::KmeansCache,
    /// Whether free disk space is under `--min-free-disk` (ingest answers 503).
    pub disk: crate::disk::DiskGuard,
}

impl Deref for AppState {
    type Target = App;
    fn deref(&self) -> &App {
        &self.0
    }
}

impl AppState {
    pub fn new(app: App) -> AppState {
        AppState(Arc::new(app))
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "lidarspace",
        description = "People positions, tracks and line maps from fixed 2-D laser range finders. \
            Units: metres, radians, seconds; `stamp` is seconds since the Unix epoch (scan time). \
            Errors are RFC 9457 `application/problem+json`.",
        license(name = "MIT")
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "rooms", description = "Rooms, sensors and pipeline settings"),
        (name = "sessions", description = "Recordings of a room"),
        (name = "scans", description = "Scan ingest from sensor gateways"),
        (name = "results", description = "People, tracks and maps"),
        (name = "tokens", description = "Room-bound ingest and read tokens"),
        (name = "live", description = "WebSocket live stream and its tickets"),
        (name = "zones", description = "Zones and counting lines of a room, versioned"),
        (name = "service", description = "Health and metrics"),
    )
)]
struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// Every documented route, before state is attached.
fn documented_routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(rooms::router())
        .merge(calibrations::router())
        .merge(sessions::router())
        .merge(scans::router())
        .merge(results::router())
        .merge(tokens::router())
        .merge(live::router())
        .merge(maps::router())
        .merge(service::router())
        .merge(recordings::router())
        .merge(summary::router())
        .merge(zones::router())
        .merge(events::router())
        .merge(webhooks::router())
}

/// The OpenAPI document the server serves at `/api/v1/openapi.json`.
pub fn openapi() -> utoipa::openapi::OpenApi {
    problem_media_type(documented_routes().into_openapi())
}

/// Problems are served as `application/problem+json` (RFC 9457); utoipa documents every
/// `body = Problem` as `application/json`, so the document is corrected here, in one place.
fn problem_media_type(openapi: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    let Ok(mut doc) = serde_json::to_value(&openapi) else {
        return openapi;
    };
    let problem = serde_json::json!({"$ref": "#/components/schemas/Problem"});
    let operations = doc
        .get_mut("paths")
        .and_then(|p| p.as_object_mut())
        .into_iter()
        .flat_map(|paths| paths.values_mut())
        .filter_map(|item| item.as_object_mut())
        .flat_map(|item| item.values_mut());
    for operation in operations {
        let responses = operation
            .get_mut("responses")
            .and_then(|r| r.as_object_mut())
            .into_iter()
            .flat_map(|r| r.values_mut());
        for response in responses {
            let Some(content) = response.get_mut("content").and_then(|c| c.as_object_mut()) else {
                continue;
            };
            if content
                .get("application/json")
                .and_then(|c| c.get("schema"))
                == Some(&problem)
                && let Some(json) = content.remove("application/json")
            {
                content.insert("application/problem+json".into(), json);
            }
        }
    }
    serde_json::from_value(doc).unwrap_or(openapi)
}

/// The whole HTTP application.
pub fn router(state: AppState) -> Router {
    let (routes, openapi) = documented_routes().split_for_parts();
    let openapi = problem_media_type(openapi);
    let body_limit = state.config.max_body_bytes;
    let web = tower_http::services::ServeDir::new(&state.config.web_dir);
    routes
        .merge(SwaggerUi::new("/docs").url("/api/v1/openapi.json", openapi))
        .fallback_service(web.fallback(axum::routing::any(not_found).with_state(state.clone())))
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(tower_http::timeout::RequestBodyDeadlineLayer::new(
            state.config.body_timeout,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            limits::shed_ingest,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            limits::per_token,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .layer(middleware::from_fn(headers::security_headers))
        .with_state(state)
}

async fn not_found() -> Response {
    ApiError::NotFound("no such route".into()).into_response()
}

/// Counts requests by matched route (not raw path, so ids do not explode the label set).
async fn count_requests(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = method_label(request.method()).to_string();
    let response = next.run(request).await;
    let response = if response.status() == StatusCode::METHOD_NOT_ALLOWED && !is_problem(&response)
    {
        let mut problem = problem_response(
            StatusCode::METHOD_NOT_ALLOWED,
            "method-not-allowed",
            "Method not allowed",
            "this route does not take that method".into(),
            Vec::new(),
            None,
        );
        if let Some(allow) = response.headers().get(axum::http::header::ALLOW) {
            problem
                .headers_mut()
                .insert(axum::http::header::ALLOW, allow.clone());
        }
        problem
    } else {
        response
    };
    state
        .metrics
        .requests
        .get_or_create(&RequestLabels {
            route,
            method,
            status: response.status().as_u16(),
        })
        .inc();
    response
}

/// The method as a metric label: the standard ones by name, any other as `other`, so
/// made-up methods cannot grow `/metrics` (one series per method otherwise).
fn method_label(method: &axum::http::Method) -> &'static str {
    use axum::http::Method;
    const KNOWN: [(Method, &str); 9] = [
        (Method::GET, "GET"),
        (Method::HEAD, "HEAD"),
        (Method::POST, "POST"),
        (Method::PUT, "PUT"),
        (Method::DELETE, "DELETE"),
        (Method::PATCH, "PATCH"),
        (Method::OPTIONS, "OPTIONS"),
        (Method::CONNECT, "CONNECT"),
        (Method::TRACE, "TRACE"),
    ];
    KNOWN
        .iter()
        .find(|(known, _)| known == method)
        .map_or("other", |(_, name)| name)
}

fn is_problem(response: &Response) -> bool {
    response
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"))
}
