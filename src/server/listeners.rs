//! The two listeners: accepting connections within limits (count, slow clients), TLS when
//! configured, and draining at shutdown.

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::TcpListenerStream;

/// How the listeners treat slow and idle clients.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at once, on each listener.
    pub max_connections: usize,
    /// Longest wait for a request's headers, and for each part of its body.
    pub client_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits {
            max_connections: 1024,
            client_timeout: Duration::from_secs(10),
        }
    }
}

/// Serves `app` on `listener` until `stop` turns true, then lets open connections finish
/// (for at most [`DRAIN`]).
///
/// axum's own `serve` has no header-read timeout and no connection limit: 100 clients that
/// send their headers one byte at a time, or 3,000 that connect and say nothing, kept their
/// connections forever. This loop is hyper's server with those settings; connections past
/// the limit are closed on arrival. With `tls`, each connection first completes its TLS
/// handshake (within the client timeout), then speaks HTTP/1.1 or HTTP/2 as ALPN chose.
pub async fn serve_http(
    listener: TcpListener,
    app: axum::Router,
    mut stop: watch::Receiver<bool>,
    limits: ConnectionLimits,
    tls: Option<tokio_rustls::TlsAcceptor>,
) {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto;
    use hyper_util::service::TowerToHyperService;
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections.max(1)));
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.client_timeout);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(Duration::from_secs(30)))
        .keep_alive_timeout(limits.client_timeout)
        .max_concurrent_streams(256);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // Out of file descriptors, for example: wait instead of spinning.
                    tracing::warn!(error = %e, "cannot accept a connection");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = async { let _ = stop.wait_for(|&s| s).await; } => break,
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(
                limit = limits.max_connections,
                "connection limit reached; closing a new connection"
            );
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(app.clone());
        match &tls {
            None => {
                let connection = builder
                    .serve_connection_with_upgrades(TokioIo::new(stream), service)
                    .into_owned();
                let connection = graceful.watch(connection);
                tokio::spawn(async move {
                    let _slot = slot;
                    let _ = connection.await;
                });
            }
            Some(acceptor) => {
                let (acceptor, builder, watcher) =
                    (acceptor.clone(), builder.clone(), graceful.watcher());
                let timeout = limits.client_timeout;
                tokio::spawn(async move {
                    let _slot = slot;
                    let stream = match tokio::time::timeout(timeout, acceptor.accept(stream)).await
                    {
                        Ok(Ok(stream)) => stream,
                        Ok(Err(e)) => {
                            tracing::debug!(error = %e, "TLS handshake failed");
                            return;
                        }
                        Err(_) => return,
                    };
                    let connection = builder
                        .serve_connection_with_upgrades(TokioIo::new(stream), service)
                        .into_owned();
                    let _ = watcher.watch(connection).await;
                });
            }
        }
    }
    drop(listener);
    tokio::select! {
        _ = graceful.shutdown() => {}
        _ = tokio::time::sleep(DRAIN) => tracing::warn!("HTTP connections still open after {DRAIN:?}; closing them"),
    }
}

/// The gRPC listener's connections, each holding one of `max` slots until it closes;
/// connections past the limit are closed on arrival (tonic's server has no such limit).
pub(super) fn counted_connections(
    listener: TcpListener,
    max: usize,
    first_byte_within: Duration,
) -> impl tokio_stream::Stream<Item = std::io::Result<Counted>> {
    let slots = Arc::new(tokio::sync::Semaphore::new(max.max(1)));
    TcpListenerStream::new(listener).filter_map(move |conn| {
        let stream = match conn {
            Ok(stream) => stream,
            Err(e) => return Some(Err(e)),
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(
                limit = max,
                "gRPC connection limit reached; closing a new connection"
            );
            return None;
        };
        // No Nagle delay: a Drive session is a ping-pong of small messages, one round trip
        // per robot command (40 ms each with Nagle and delayed ACKs).
        let _ = stream.set_nodelay(true);
        Some(Ok(Counted {
            stream,
            _slot: slot,
            first_byte: Some(Box::pin(tokio::time::sleep(first_byte_within))),
        }))
    })
}

/// A TCP connection that gives its slot back when it is dropped, and fails when its client
/// sends nothing within the client timeout (so that silent connections cannot keep every slot:
/// HTTP/2 pings only start once the client has spoken).
pub(super) struct Counted {
    stream: tokio::net::TcpStream,
    _slot: tokio::sync::OwnedSemaphorePermit,
    /// Until the first byte arrives: when the client must have sent it.
    first_byte: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

impl tokio::io::AsyncRead for Counted {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let read = std::pin::Pin::new(&mut this.stream).poll_read(cx, buf);
        if let Some(deadline) = &mut this.first_byte {
            if buf.filled().len() > before {
                this.first_byte = None;
            } else if read.is_pending()
                && std::future::Future::poll(deadline.as_mut(), cx).is_ready()
            {
                return std::task::Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "the client sent nothing within the client timeout",
                )));
            }
        }
        read
    }
}

impl tokio::io::AsyncWrite for Counted {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

/// Longest wait for open connections at shutdown.
const DRAIN: Duration = Duration::from_secs(20);
