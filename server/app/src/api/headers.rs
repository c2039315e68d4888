//! Security headers on every response: what a browser may load, run and frame from this
//! server. The viewer (`web/`) has no inline script or style, so its policy allows only
//! the server's own files; the Swagger UI at `/docs` gets the same framing and sniffing
//! rules with the inline styles it needs.

use axum::extract::Request;
use axum::http::{HeaderName, HeaderValue, header};
use axum::middleware::Next;
use axum::response::Response;

/// The viewer's policy: its own scripts, styles and sockets only; no plugins, no framing,
/// no `<base>` rewriting. `data:` images are its empty favicon.
const VIEWER_CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
    img-src 'self' data:; connect-src 'self'; object-src 'none'; base-uri 'none'; \
    form-action 'self'; frame-ancestors 'none'";

/// Swagger UI sets styles inline and shows its logo as `data:`.
const DOCS_CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
    img-src 'self' data:; connect-src 'self'; object-src 'none'; base-uri 'none'; \
    frame-ancestors 'none'";

/// Adds the headers to each response, keeping any a handler set itself.
pub async fn security_headers(request: Request, next: Next) -> Response {
    let csp = if request.uri().path().starts_with("/docs") {
        DOCS_CSP
    } else {
        VIEWER_CSP
    };
    let mut response = next.run(request).await;
    let headers = response.headers_mut();
    let set: [(HeaderName, &'static str); 3] = [
        (header::CONTENT_SECURITY_POLICY, csp),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::REFERRER_POLICY, "no-referrer"),
    ];
    for (name, value) in set {
        headers
            .entry(name)
            .or_insert(HeaderValue::from_static(value));
    }
    response
}
