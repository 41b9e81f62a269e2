# More replicas when the workers are busy: synthesis is CPU-bound, so CPU is the load signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dmg
  labels:
    app.kubernetes.io/name: dmg
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dmg
  minReplicas: 3
  maxReplicas: 12
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # A replica holds its index in memory and its clients' connections: leave slowly.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
