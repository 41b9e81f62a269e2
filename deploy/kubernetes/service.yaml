# Headless service: DNS answers with every ready replica's address, so clients balance over
# them (gRPC round_robin) instead of pinning one through a virtual IP:
#   dns:///dmg.NAMESPACE.svc.cluster.local:50051
apiVersion: v1
kind: Service
metadata:
  name: dmg
  labels:
    app.kubernetes.io/name: dmg
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: dmg
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
      protocol: TCP
