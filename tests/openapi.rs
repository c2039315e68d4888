//! The checked-in OpenAPI document must be what the server generates.
//! Run with `UPDATE_OPENAPI=1` to rewrite it after changing the API.

#[test]
fn checked_in_openapi_document_is_current() {
    let generated = serde_json::to_string_pretty(&lidarspace::api::openapi())
        .expect("the document serialises")
        + "\n";
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../openapi/openapi.json");
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::write(path, &generated).expect("openapi/openapi.json is writable");
    }
    let checked_in = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        checked_in == generated,
        "openapi/openapi.json is out of date; run `UPDATE_OPENAPI=1 cargo test -p lidarspace --test e2e openapi` and commit it"
    );
}
