//! Pagination of the list routes: `?limit=N` (default [`DEFAULT_LIMIT`], at most [`MAX_LIMIT`]) and
//! `?cursor=` (opaque: the `next_cursor` of the page before). A page is taken from the rows the
//! caller may see, in the store's stable order, after the cursor's sort key; the cursor holds only
//! the sort key of the last row of the page before (a row the caller saw), so it leaks nothing of
//! other tenants, and a row deleted or added meanwhile neither repeats nor skips the others.

use crate::service::problem::Problem;
use axum::extract::Query;
use axum::http::Uri;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use base64::Engine;
use serde::de::DeserializeOwned;
use serde::Serialize;

pub const DEFAULT_LIMIT: usize = 100;
pub const MAX_LIMIT: usize = 1000;

/// A page of rows and the cursor of the next one (`None` at the end).
pub struct Page<T> {
    pub rows: Vec<T>,
    pub next_cursor: Option<String>,
}

/// The query's `limit` and `cursor` (the last of each given): 422 for a limit outside 1..=1000.
pub fn params(uri: &Uri) -> Result<(usize, Option<String>), Problem> {
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri)
        .map_err(|e| Problem::bad_request(format!("unreadable query string: {}", e.body_text())))?;
    let last = |name: &str| {
        pairs
            .iter()
            .filter(|(k, _)| k == name)
            .map(|(_, v)| v.clone())
            .next_back()
    };
    let limit = match last("limit") {
        None => DEFAULT_LIMIT,
        Some(s) => match s.trim().parse::<usize>() {
            Ok(n) if (1..=MAX_LIMIT).contains(&n) => n,
            _ => {
                let mut shown = s.clone();
                shown.truncate(64);
                return Err(Problem::validation(format!(
                    "limit must be an integer from 1 to {MAX_LIMIT} (got '{shown}')"
                ))
                .with("parameter", "limit".into()));
            }
        },
    };
    Ok((limit, last("cursor")))
}

fn encode<K: Serialize>(list: &str, key: &K) -> String {
    URL_SAFE_NO_PAD.encode(serde_json::to_vec(&(list, key)).expect("a sort key serializes"))
}

fn decode<K: DeserializeOwned>(list: &str, cursor: &str) -> Result<K, Problem> {
    let bad = || {
        Problem::validation(format!(
            "cursor is not a next_cursor of this list ({list}); start again without one"
        ))
        .with("parameter", "cursor".into())
    };
    let bytes = URL_SAFE_NO_PAD
        .decode(cursor.as_bytes())
        .map_err(|_| bad())?;
    let (kind, key): (String, K) = serde_json::from_slice(&bytes).map_err(|_| bad())?;
    if kind != list {
        return Err(bad());
    }
    Ok(key)
}

/// The page that `uri` asks of `rows` (those the caller may see, sorted by `key` ascending): 422 for
/// a bad limit or a cursor not made by this list.
pub fn paginate<T, K>(
    list: &str,
    rows: impl IntoIterator<Item = T>,
    key: impl Fn(&T) -> K,
    uri: &Uri,
) -> Result<Page<T>, Problem>
where
    K: Ord + Serialize + DeserializeOwned,
{
    let (limit, cursor) = params(uri)?;
    let after: Option<K> = cursor.as_deref().map(|c| decode(list, c)).transpose()?;
    let mut page: Vec<T> = rows
        .into_iter()
        .filter(|r| after.as_ref().is_none_or(|a| key(r) > *a))
        .take(limit + 1)
        .collect();
    let next_cursor = if page.len() > limit {
        page.truncate(limit);
        page.last().map(|r| encode(list, &key(r)))
    } else {
        None
    };
    Ok(Page {
        rows: page,
        next_cursor,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn uri(q: &str) -> Uri {
        format!("/v1/x{q}").parse().unwrap()
    }

    #[test]
    fn pages_follow_each_other_to_the_end() {
        let rows: Vec<i64> = (1..=7).collect();
        let mut seen = vec![];
        let mut q = "?limit=3".to_string();
        loop {
            let p = paginate("jobs", rows.clone(), |r| *r, &uri(&q)).unwrap();
            seen.extend(p.rows);
            match p.next_cursor {
                Some(c) => q = format!("?limit=3&cursor={c}"),
                None => break,
            }
        }
        assert_eq!(seen, rows);
    }

    #[test]
    fn bad_limits_and_foreign_cursors_are_422() {
        for q in ["?limit=0", "?limit=1001", "?limit=x", "?limit=-1"] {
            let e = paginate("jobs", vec![1i64], |r| *r, &uri(q)).err().unwrap();
            assert_eq!(e.status.as_u16(), 422, "{q}");
        }
        let c = encode("meshes", &("2024".to_string(), "a".to_string()));
        let e = paginate("jobs", vec![1i64], |r| *r, &uri(&format!("?cursor={c}")))
            .err()
            .unwrap();
        assert_eq!(e.status.as_u16(), 422);
        let e = paginate("jobs", vec![1i64], |r| *r, &uri("?cursor=%%%"))
            .err()
            .unwrap();
        assert!(matches!(e.status.as_u16(), 400 | 422));
    }
}
