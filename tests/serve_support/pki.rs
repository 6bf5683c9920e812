//! A test certificate authority made at test time (rcgen): a CA, a server certificate for
//! `localhost` and 127.0.0.1, a client certificate it signed, and a client certificate from an
//! unrelated CA. Written as PEM files into a directory, as users would give them.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

pub struct Pki {
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
    /// A CA unrelated to the server's, and a client certificate it signed.
    pub rogue_ca: PathBuf,
    pub rogue_cert: PathBuf,
    pub rogue_key: PathBuf,
}

fn authority(name: &str) -> (String, Issuer<'static, KeyPair>) {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let key = KeyPair::generate().unwrap();
    let cert = params.self_signed(&key).unwrap();
    (cert.pem(), Issuer::new(params, key))
}

fn leaf(
    names: &[&str],
    purpose: ExtendedKeyUsagePurpose,
    issuer: &Issuer<'static, KeyPair>,
) -> (String, String) {
    let mut params =
        CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
    params.distinguished_name.push(DnType::CommonName, names[0]);
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![purpose];
    let key = KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

impl Pki {
    pub fn write(dir: &Path) -> Pki {
        let (ca_pem, ca) = authority("wmunit test CA");
        let (rogue_ca_pem, rogue_ca) = authority("someone else's CA");
        let (server_cert, server_key) = leaf(
            &["localhost", "127.0.0.1"],
            ExtendedKeyUsagePurpose::ServerAuth,
            &ca,
        );
        let (client_cert, client_key) = leaf(&["client"], ExtendedKeyUsagePurpose::ClientAuth, &ca);
        let (rogue_cert, rogue_key) =
            leaf(&["rogue"], ExtendedKeyUsagePurpose::ClientAuth, &rogue_ca);
        let put = |name: &str, pem: &str| {
            let p = dir.join(name);
            std::fs::write(&p, pem).unwrap();
            p
        };
        Pki {
            ca: put("ca.pem", &ca_pem),
            server_cert: put("server.pem", &server_cert),
            server_key: put("server.key", &server_key),
            client_cert: put("client.pem", &client_cert),
            client_key: put("client.key", &client_key),
            rogue_ca: put("rogue-ca.pem", &rogue_ca_pem),
            rogue_cert: put("rogue.pem", &rogue_cert),
            rogue_key: put("rogue.key", &rogue_key),
        }
    }

    pub fn read(p: &Path) -> Vec<u8> {
        std::fs::read(p).unwrap()
    }

    /// The server's TLS settings; with `mutual`, clients need a certificate from the CA.
    pub fn server_tls(&self, mutual: bool) -> wmunit_server::ServerTls {
        wmunit_server::ServerTls::from_pem(
            Pki::read(&self.server_cert),
            Pki::read(&self.server_key),
            mutual.then(|| Pki::read(&self.ca)),
        )
    }
}
