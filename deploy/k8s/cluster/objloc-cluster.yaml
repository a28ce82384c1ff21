# objloc nodes sharing one map through NATS JetStream (cluster mode; see
# deploy/README.md "Cluster"). NATS itself comes from its Helm chart with
# nats-values.yaml. Each pod's sled store is a materialised copy of the
# shared map, rebuilt from JetStream when the pod starts on an empty volume,
# so a Deployment with an emptyDir is enough; /readyz stays 503 until the
# copy has caught up and whenever it falls more than cluster_max_lag_records
# behind. Apply: kubectl apply -f deploy/k8s/cluster/objloc-cluster.yaml
apiVersion: v1
kind: Secret
metadata:
  name: objloc-tokens
type: Opaque
stringData:
  OBJLOC_TOKENS: "replace-with-a-long-random-token"
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: objloc-cluster-config
data:
  objloc.toml: |
    data_dir = "/var/lib/objloc"
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    map_kind = "landmarks"
    max_in_flight = 64
    deadline_ms = 2000
    # Behind the Service every connection may come from the same proxy address.
    max_connections_per_client = 0
    cluster = ["nats://nats:4222"]
    cluster_bucket = "objloc_map"
    cluster_replicas = 3
    cluster_max_lag_records = 1000
    cluster_write_timeout_ms = 5000
    cluster_lease_ms = 10000
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: objloc
  labels: {app: objloc}
spec:
  replicas: 3
  selector:
    matchLabels: {app: objloc}
  template:
    metadata:
      labels: {app: objloc}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: objloc}
      containers:
        - name: objloc-server
          image: objloc:latest
          env:
            - name: OBJLOC_CONFIG
              value: /etc/objloc/objloc.toml
            - name: OBJLOC_NODE
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          envFrom:
            - secretRef: {name: objloc-tokens}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          startupProbe:
            # A new pod replays the shared map before it listens.
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 150
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
          resources:
            # Sizing: deploy/README.md ("Cluster": ~0.2 ms of CPU per localisation measured).
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/objloc}
            - {name: config, mountPath: /etc/objloc}
      terminationGracePeriodSeconds: 30
      volumes:
        - name: data
          emptyDir: {sizeLimit: 10Gi}
        - name: config
          configMap: {name: objloc-cluster-config}
---
apiVersion: v1
kind: Service
metadata:
  name: objloc
  labels: {app: objloc}
spec:
  selector: {app: objloc}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 8080, targetPort: http}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: objloc
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: objloc
  minReplicas: 3
  maxReplicas: 24
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 60}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
