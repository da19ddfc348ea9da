//! A minimal blocking HTTP/1.1 client for the benchmarks (one connection per request,
//! `Connection: close`), so that the load they measure is the server's and not a client library's.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// One request.
pub struct Request<'a> {
    pub method: &'a str,
    pub path: &'a str,
    pub content_type: Option<&'a str>,
    /// A bearer token (`Authorization: Bearer ...`).
    pub token: Option<&'a str>,
    pub body: &'a [u8],
}

/// An answer: status, whether it carried a Retry-After, body (de-chunked).
pub struct Answer {
    pub status: u16,
    pub retry_after: bool,
    pub body: Vec<u8>,
}

/// Send `req` to `addr` over a fresh connection and read the whole answer; `timeout` bounds each
/// read and write.
pub fn exchange(addr: SocketAddr, req: &Request, timeout: Duration) -> Result<Answer, String> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(10))
        .map_err(|e| format!("connect to {addr}: {e}"))?;
    s.set_read_timeout(Some(timeout)).ok();
    s.set_write_timeout(Some(timeout)).ok();
    s.set_nodelay(true).ok();
    let mut head = format!(
        "{} {} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nAccept: application/json\r\nContent-Length: {}\r\n",
        req.method,
        req.path,
        req.body.len()
    );
    if let Some(ct) = req.content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    if let Some(t) = req.token {
        head.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    head.push_str("\r\n");
    let mut bytes = head.into_bytes();
    bytes.extend_from_slice(req.body);
    s.write_all(&bytes).map_err(|e| format!("send: {e}"))?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf)
        .map_err(|e| format!("receive: {e}"))?;
    parse_answer(&buf)
}

pub fn parse_answer(buf: &[u8]) -> Result<Answer, String> {
    let end = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or("no HTTP header in the answer")?;
    let head = String::from_utf8_lossy(&buf[..end]);
    let mut lines = head.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse::<u16>().ok())
        .ok_or("no HTTP status in the answer")?;
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_ascii_lowercase()))
        .collect();
    let has =
        |name: &str, pred: &dyn Fn(&str) -> bool| headers.iter().any(|(k, v)| k == name && pred(v));
    let retry_after = has("retry-after", &|v| !v.is_empty());
    let raw = &buf[end + 4..];
    let body = if has("transfer-encoding", &|v| v.contains("chunked")) {
        dechunk(raw)?
    } else {
        raw.to_vec()
    };
    Ok(Answer {
        status,
        retry_after,
        body,
    })
}

fn dechunk(raw: &[u8]) -> Result<Vec<u8>, String> {
    let (mut body, mut at) = (Vec::new(), 0);
    loop {
        let line_end = raw[at..]
            .windows(2)
            .position(|w| w == b"\r\n")
            .ok_or("truncated chunk")?;
        let size_text = String::from_utf8_lossy(&raw[at..at + line_end]);
        let size = usize::from_str_radix(size_text.split(';').next().unwrap_or("").trim(), 16)
            .map_err(|_| format!("bad chunk size '{size_text}'"))?;
        at += line_end + 2;
        if size == 0 {
            return Ok(body);
        }
        body.extend_from_slice(raw.get(at..at + size).ok_or("truncated chunk")?);
        at += size + 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_parse_with_retry_after_and_chunks() {
        let a = parse_answer(
            b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 2\r\ncontent-length: 2\r\n\r\n{}",
        )
        .unwrap();
        assert_eq!(
            (a.status, a.retry_after, a.body.as_slice()),
            (503, true, &b"{}"[..])
        );
        let a = parse_answer(
            b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n",
        )
        .unwrap();
        assert_eq!(
            (a.status, a.retry_after, a.body.as_slice()),
            (200, false, &b"abcde"[..])
        );
        assert!(parse_answer(b"garbage").is_err());
        assert!(
            parse_answer(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n").is_err()
        );
    }
}
