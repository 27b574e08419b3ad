//! Certificates made for a test: an authority, a `localhost` certificate it signed, and an
//! unrelated authority a client may wrongly trust. Also compiled into the end-to-end tests
//! (`tests/src/lib.rs`), which start the same coordinator over TLS.

use rcgen::{BasicConstraints, CertificateParams, IsCa, KeyPair};

/// PEM text of a test authority and of the `localhost` certificate and key it signed.
pub struct Certificates {
    /// The authority's certificate: what a client trusts.
    pub ca: String,
    /// The server's certificate, for `localhost`.
    pub cert: String,
    /// The server certificate's private key.
    pub key: String,
}

/// A fresh authority and a `localhost` certificate signed by it.
pub fn localhost() -> Certificates {
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["localhost".to_string()])
        .unwrap()
        .signed_by(&key, &ca, &ca_key)
        .unwrap();
    Certificates {
        ca: ca.pem(),
        cert: cert.pem(),
        key: key.serialize_pem(),
    }
}

/// A self-signed certificate of no relation to [`localhost`]'s authority (PEM): a client
/// trusting only it must refuse the server.
pub fn unrelated_authority() -> String {
    let key = KeyPair::generate().unwrap();
    CertificateParams::new(Vec::<String>::new())
        .unwrap()
        .self_signed(&key)
        .unwrap()
        .pem()
}
