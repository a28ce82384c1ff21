# One objloc node: a StatefulSet (sled needs a persistent volume and a single
# writer), its Service, and the token Secret. Apply: kubectl apply -f deploy/k8s/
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
  name: objloc-config
data:
  objloc.toml: |
    data_dir = "/var/lib/objloc"
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    max_in_flight = 64
    deadline_ms = 2000
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: objloc
  labels: {app: objloc}
spec:
  serviceName: objloc
  replicas: 1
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
      containers:
        - name: objloc-server
          image: objloc:latest
          args: []
          env:
            - name: OBJLOC_CONFIG
              value: /etc/objloc/objloc.toml
          envFrom:
            - secretRef: {name: objloc-tokens}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
          resources:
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
        - name: config
          configMap: {name: objloc-config}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 10Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: objloc
spec:
  selector: {app: objloc}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: http, port: 8080, targetPort: http}
