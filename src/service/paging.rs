//! The paging of listings: page sizes and the page token, checked once for both faces.

use super::UrsaError;
use crate::model::PageRequest;

/// Default and largest page sizes of listings.
pub const DEFAULT_PAGE_SIZE: usize = 50;
pub const MAX_PAGE_SIZE: usize = 500;

/// Builds a [`PageRequest`] from the optional size and token of a listing request.
pub fn page_request(limit: Option<usize>, token: Option<&str>) -> Result<PageRequest, UrsaError> {
    let limit = match limit {
        None | Some(0) => DEFAULT_PAGE_SIZE,
        Some(l) if l > MAX_PAGE_SIZE => {
            return Err(UrsaError::invalid(
                "page_size",
                format!("must be at most {MAX_PAGE_SIZE}"),
            ));
        }
        Some(l) => l,
    };
    let after = match token.filter(|t| !t.is_empty()) {
        None => None,
        Some(t) => Some(t.parse::<i64>().map_err(|_| {
            UrsaError::invalid("page_token", "is not a token from a previous page")
        })?),
    };
    Ok(PageRequest { limit, after })
}
