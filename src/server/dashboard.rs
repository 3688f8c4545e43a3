//! The dashboard's HTTP routes, merged into the API of [`super::http`]: the page and the
//! charting library it draws with, all embedded in the binary, so the page works offline and
//! loads nothing from elsewhere.
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | GET | `/dashboard` | the page (`dashboard.html`); its API calls carry the token from the URL fragment |
//! | GET | `/dashboard/uPlot.iife.min.js` | uPlot 1.6.32 (MIT), vendored unchanged in `vendor/uplot/` |
//! | GET | `/dashboard/uPlot.min.css` | uPlot's styles |
//! | GET | `/dashboard/uPlot.LICENSE.txt` | uPlot's licence |

use axum::http::{header, HeaderValue};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

use super::http_state::Api;

/// The vendored files change only with the binary: a day in the browser's cache, then asked
/// again (the page itself is not cached, so a new server's page arrives at once).
const VENDORED_CACHE: &str = "public, max-age=86400";

pub fn routes() -> Router<Api> {
    Router::new()
        .route("/dashboard", get(page))
        .route(
            "/dashboard/uPlot.iife.min.js",
            get(|| vendored("text/javascript; charset=utf-8", UPLOT_JS)),
        )
        .route(
            "/dashboard/uPlot.min.css",
            get(|| vendored("text/css; charset=utf-8", UPLOT_CSS)),
        )
        .route(
            "/dashboard/uPlot.LICENSE.txt",
            get(|| vendored("text/plain; charset=utf-8", UPLOT_LICENSE)),
        )
}

const UPLOT_JS: &str = include_str!("vendor/uplot/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("vendor/uplot/uPlot.min.css");
const UPLOT_LICENSE: &str = include_str!("vendor/uplot/LICENSE");

/// The dashboard: one embedded page that draws the runs from the JSON API with uPlot.
async fn page() -> impl IntoResponse {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/html; charset=utf-8"),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        include_str!("dashboard.html"),
    )
}

async fn vendored(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static(VENDORED_CACHE),
            ),
        ],
        body,
    )
}
