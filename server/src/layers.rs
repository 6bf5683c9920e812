//! Cross-cutting response rewriting, applied as a tower layer around every service.

use http::HeaderValue;

/// tonic refuses a request larger than `max_decoding_message_size` with OUT_OF_RANGE before any
/// handler runs. A too-large request is a bad request like any other, so the service answers
/// INVALID_ARGUMENT, naming the limit (clients can read it in `ModelInfo.max_message_bytes`).
pub fn oversize_is_invalid_argument<B>(
    mut res: http::Response<B>,
    limit: usize,
) -> http::Response<B> {
    // tonic attaches the status of an error answered before the handler to the response.
    let Some(found) = res.extensions().get::<tonic::Status>().and_then(|s| {
        (s.code() == tonic::Code::OutOfRange && s.message().contains("message length too large"))
            .then(|| {
                s.message()
                    .split("found ")
                    .nth(1)
                    .and_then(|m| m.split(' ').next())
                    .map_or(String::new(), |n| format!(", got {n} bytes"))
            })
    }) else {
        return res;
    };
    let status = tonic::Status::invalid_argument(format!(
        "request: expected a message of at most {limit} bytes (ModelInfo.max_message_bytes){found}"
    ));
    let headers = res.headers_mut();
    headers.remove("grpc-message");
    if status.add_header(headers).is_err() {
        headers.insert("grpc-status", HeaderValue::from_static("3"));
    }
    res.extensions_mut().insert(status);
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewrites_only_the_oversize_error() {
        let res = |status: tonic::Status| status.into_http::<()>();
        let r = oversize_is_invalid_argument(
            res(tonic::Status::out_of_range(
                "Error, decoded message length too large: found 5000 bytes, the limit is: 100 bytes",
            )),
            100,
        );
        assert_eq!(r.headers()["grpc-status"], "3");
        let m = r
            .extensions()
            .get::<tonic::Status>()
            .unwrap()
            .message()
            .to_string();
        assert!(
            m.starts_with("request: expected a message of at most 100 bytes"),
            "{m}"
        );
        assert!(m.ends_with("got 5000 bytes"), "{m}");
        assert!(
            r.headers()["grpc-message"]
                .to_str()
                .unwrap()
                .starts_with("request:%20expected")
        );
        let r = oversize_is_invalid_argument(res(tonic::Status::out_of_range("other")), 100);
        assert_eq!(r.headers()["grpc-status"], "11");
        let r = oversize_is_invalid_argument(res(tonic::Status::invalid_argument("x")), 100);
        assert_eq!(r.headers()["grpc-status"], "3");
    }
}
