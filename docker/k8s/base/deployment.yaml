apiVersion: apps/v1
kind: Deployment
metadata:
  name: stereo-rcnn
spec:
  replicas: 2  # the HorizontalPodAutoscaler takes over from here
  revisionHistoryLimit: 3
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  selector:
    matchLabels: {}
  template:
    metadata:
      labels: {}
    spec:
      # A Service named stereo-rcnn would otherwise inject STEREO_RCNN_PORT=tcp://... into the pods,
      # which is the server's own setting (an integer): no service links.
      enableServiceLinks: false
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001   # the image's numeric non-root user (docker/Dockerfile)
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: detector
          image: stereo-rcnn
          imagePullPolicy: IfNotPresent
          # the image's CMD (stereo-rcnn serve --host 0.0.0.0); every setting comes from the ConfigMap
          envFrom:
            - configMapRef: {name: stereo-rcnn-settings}
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          # CPU = STEREO_RCNN_WORKERS x STEREO_RCNN_THREADS onnxruntime threads; requests = limits, so
          # the threads are never throttled below what the session was sized for. Memory: one lite
          # session is ~350 MB resident; uploads up to 32 MiB each for the running and queued requests.
          resources:
            requests: {cpu: "2", memory: 768Mi}
            limits: {cpu: "2", memory: 1536Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities: {drop: [ALL]}
          # the model loads after the process answers: /healthz at once, /readyz once the session is
          # in memory. The startup probe gives the load up to 2 minutes before liveness counts.
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            # let the Service drop the pod from its endpoints before uvicorn stops accepting
            preStop:
              exec:
                command: ["python3", "-c", "import time; time.sleep(5)"]
          volumeMounts:
            # the only writable path: large multipart uploads spool to /tmp
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 320Mi}
