//! Reading the HTML ratectl writes (the calibration certificates) the way a browser's DOM would: CSS
//! selectors over the parsed document, with each element's text whitespace-normalised. Shared by the
//! certificate's unit tests (controller) and the end-to-end certificate tests.

pub use scraper::Html;
use scraper::Selector;

/// A CSS selector; a selector that does not parse fails the test.
pub fn sel(css: &str) -> Selector {
    Selector::parse(css).unwrap_or_else(|e| panic!("bad CSS selector {css:?}: {e}"))
}

/// The whitespace-normalised text of every element matching `css`, in document order.
pub fn texts(doc: &Html, css: &str) -> Vec<String> {
    doc.select(&sel(css))
        .map(|e| {
            e.text()
                .collect::<String>()
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect()
}

/// The text of the one element matching `css`; fails the test when there are none or several.
pub fn one(doc: &Html, css: &str) -> String {
    let t = texts(doc, css);
    assert_eq!(t.len(), 1, "{css}: {t:?}");
    t[0].clone()
}
