# dmg-server replicas. Apply with the rest of this folder into a namespace of your choice:
#   kubectl apply -n NAMESPACE -f deploy/kubernetes/
# Clients balance over the replicas themselves through the headless service (service.yaml):
#   target dns:///dmg.NAMESPACE.svc.cluster.local:50051
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dmg
  labels:
    app.kubernetes.io/name: dmg
    app.kubernetes.io/component: server
spec:
  replicas: 3
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: dmg
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dmg
        app.kubernetes.io/component: server
      annotations:
        # Prometheus' kubernetes_sd pod role (annotation convention); a ServiceMonitor is in
        # optional/servicemonitor.yaml for the Prometheus Operator.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # --grace (20 s) for calls in flight, plus the time to stop the workers.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        # One dead node should take one replica, not all of them.
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: dmg
      containers:
        - name: dmg-server
          image: registry.example.com/studio/dmg-server:0.1.0
          imagePullPolicy: IfNotPresent
          args:
            - --index=/index/dmg.dmgidx
            # To index a mounted dataset at start instead (cached in /cache):
            # - --data=/dataset
            - --host=0.0.0.0
            - --port=50051
            - --health-port=8081
            - --workers=2
            - --tls-cert=/tls/tls.crt
            - --tls-key=/tls/tls.key
            # mTLS: also require client certificates signed by the secret's ca.crt
            # - --tls-client-ca=/tls/ca.crt
            - --tokens=/tokens/tokens.txt
            - --grace=20
            # Connections age out so that clients re-resolve the headless service and find
            # replicas the autoscaler added (calls in flight are never cut).
            - --max-connection-age-s=300
            # One call may grow its worker by this much (watched; bench/pod_memory.py).
            - --max-call-mb=768
            # Prometheus metrics over plain HTTP on the pod's address (README "Observability").
            - --metrics-port=9100
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: health
              containerPort: 8081
              protocol: TCP
            - name: metrics
              containerPort: 9100
              protocol: TCP
          # Kubernetes' own gRPC probe (grpc.health.v1), on the plaintext health-only port:
          # the probe speaks neither TLS nor tokens.
          startupProbe:
            grpc:
              port: 8081
              service: dmg.v1.DmgService
            periodSeconds: 5
            failureThreshold: 120  # up to 10 min to load (or index) the database
          readinessProbe:
            grpc:
              port: 8081
              service: dmg.v1.DmgService
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 8081
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          # Sized from measured memory (bench/pod_memory.py, dataset 2, --workers 2 plus the
          # express worker: total PSS 712 MiB idle, 718 MiB at peak under load). Request: the
          # peak plus 25 %. Limit: the peak plus one call at --max-call-mb, plus headroom.
          # CPU: one core per regular worker; the HPA scales on it.
          resources:
            requests:
              cpu: "2"
              memory: 896Mi
            limits:
              memory: 1664Mi
          env:
            - name: DMG_CACHE
              value: /cache
            - name: TMPDIR
              value: /tmp
            - name: NUMBA_CACHE_DIR  # the build's compiled kernels (the root is read-only)
              value: /tmp/numba
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: index
              mountPath: /index
              readOnly: true
            - name: tls
              mountPath: /tls
              readOnly: true
            - name: tokens
              mountPath: /tokens
              readOnly: true
            - name: cache
              mountPath: /cache
            - name: tmp
              mountPath: /tmp
      volumes:
        # The index file (dmg index build ... -o dmg.dmgidx) on a read-only volume shared by
        # all replicas; README "Deployment" shows how to fill it.
        - name: index
          persistentVolumeClaim:
            claimName: dmg-index
            readOnly: true
        - name: tls
          secret:
            secretName: dmg-tls
            defaultMode: 0440
        - name: tokens
          secret:
            secretName: dmg-tokens
            defaultMode: 0440
        - name: cache
          emptyDir:
            sizeLimit: 2Gi
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
