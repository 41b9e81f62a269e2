# The secrets deployment.yaml mounts. Prefer creating them from files (README "Deployment"):
#   kubectl -n NAMESPACE create secret generic dmg-tls \
#     --from-file=tls.crt=server.pem --from-file=tls.key=server.key --from-file=ca.crt=ca.pem
#   kubectl -n NAMESPACE create secret generic dmg-tokens --from-file=tokens.txt
# (cert-manager can write dmg-tls instead.) This file only shows their shape: it sits in a
# subfolder, so `kubectl apply -f deploy/kubernetes/` (not recursive) never applies it.
apiVersion: v1
kind: Secret
metadata:
  name: dmg-tls
  labels:
    app.kubernetes.io/name: dmg
type: Opaque
stringData:
  tls.crt: |
    -----BEGIN CERTIFICATE-----
    (the server certificate chain, with the DNS names clients use:
     dmg.NAMESPACE.svc.cluster.local and *.dmg.NAMESPACE.svc.cluster.local)
    -----END CERTIFICATE-----
  tls.key: |
    -----BEGIN PRIVATE KEY-----
    (its key)
    -----END PRIVATE KEY-----
  ca.crt: |
    -----BEGIN CERTIFICATE-----
    (the CA of client certificates, for --tls-client-ca)
    -----END CERTIFICATE-----
---
apiVersion: v1
kind: Secret
metadata:
  name: dmg-tokens
  labels:
    app.kubernetes.io/name: dmg
type: Opaque
stringData:
  # dmg-server tokens add NAME --tokens tokens.txt (prints the token once, stores its hash)
  tokens.txt: |
    # dmg-server tokens: sha256 of the token, then its holder's name
    sha256:0000000000000000000000000000000000000000000000000000000000000000 example-editor
