# For the Prometheus Operator (CRD monitoring.coreos.com/v1, not part of Kubernetes itself):
# scrape every replica's metrics port through the headless service.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: dmg
  labels:
    app.kubernetes.io/name: dmg
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: dmg
  endpoints:
    - port: metrics
      path: /metrics
      interval: 30s
