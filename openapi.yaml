openapi: 3.1.0
info:
  title: Puppeteer3D API
  description: Rig static 3D models (skeleton + skinning) and animate them from a reference video. Every error is RFC 9457
    application/problem+json with a stable `code`.
  version: 1.0.0
paths:
  /v1/uploads:
    post:
      tags:
      - uploads
      summary: Upload a mesh, rigged GLB or video
      operationId: create_upload_v1_uploads_post
      requestBody:
        content:
          multipart/form-data:
            schema:
              properties:
                file:
                  type: string
                  format: binary
              type: object
              required:
              - file
        required: true
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Upload'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/uploads/presign:
    post:
      tags:
      - uploads
      summary: 'Direct-to-S3 upload: a presigned POST form with a size cap; then call :complete'
      operationId: presign_upload_v1_uploads_presign_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/PresignRequest'
        required: true
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PresignedUpload'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/uploads/{upload_id}:complete:
    post:
      tags:
      - uploads
      summary: 'Register a presigned upload once its object is in S3: checked like a direct upload'
      operationId: complete_upload_v1_uploads__upload_id__complete_post
      parameters:
      - name: upload_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^upl_[0-9a-f]{32}$
          title: Upload Id
      - name: filename
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 255
          - type: 'null'
          title: Filename
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Upload'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/uploads/{upload_id}:
    get:
      tags:
      - uploads
      summary: An upload's type, size, checksum and probe results
      operationId: get_upload_v1_uploads__upload_id__get
      parameters:
      - name: upload_id
        in: path
        required: true
        schema:
          type: string
          title: Upload Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Upload'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs:
    post:
      tags:
      - jobs
      summary: Create a rig, animate, pipeline or render job
      operationId: create_job_v1_jobs_post
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/JobCreate'
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          headers:
            Location:
              schema:
                type: string
            Retry-After:
              schema:
                type: integer
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
    get:
      tags:
      - jobs
      summary: List jobs, newest first
      operationId: list_jobs_v1_jobs_get
      parameters:
      - name: status
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            pattern: ^(queued|running|succeeded|failed|cancelled)$
          - type: 'null'
          title: Status
      - name: type
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            pattern: ^(rig|animate|pipeline|render)$
          - type: 'null'
          title: Type
      - name: ids
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 4000
          - type: 'null'
          description: comma-separated job ids
          title: Ids
        description: comma-separated job ids
      - name: page_size
        in: query
        required: false
        schema:
          type: integer
          maximum: 100
          minimum: 1
          default: 20
          title: Page Size
      - name: page_token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 512
          - type: 'null'
          title: Page Token
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}:
    get:
      tags:
      - jobs
      summary: A job's status, progress and outputs
      operationId: get_job_v1_jobs__job_id__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
        '304':
          description: Not modified (If-None-Match)
  /v1/jobs/{job_id}:cancel:
    post:
      tags:
      - jobs
      summary: Cancel a queued or running job
      operationId: cancel_job_v1_jobs__job_id__cancel_post
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}/outputs/{name}:
    get:
      tags:
      - jobs
      summary: Download one output
      operationId: download_output_v1_jobs__job_id__outputs__name__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/octet-stream: {}
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
        '307':
          description: Redirect to a presigned URL
  /v1/webhooks:
    get:
      tags:
      - webhooks
      summary: The tenant's webhook endpoints
      operationId: list_webhooks_v1_webhooks_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/WebhookList'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
    post:
      tags:
      - webhooks
      summary: Register a webhook endpoint (its secret is returned once)
      operationId: create_webhook_v1_webhooks_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/WebhookCreate'
        required: true
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Webhook'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/webhooks/{webhook_id}:
    get:
      tags:
      - webhooks
      summary: One webhook endpoint
      operationId: get_webhook_v1_webhooks__webhook_id__get
      parameters:
      - name: webhook_id
        in: path
        required: true
        schema:
          type: string
          title: Webhook Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Webhook'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
    delete:
      tags:
      - webhooks
      summary: Delete a webhook endpoint
      operationId: delete_webhook_v1_webhooks__webhook_id__delete
      parameters:
      - name: webhook_id
        in: path
        required: true
        schema:
          type: string
          title: Webhook Id
      responses:
        '204':
          description: Successful Response
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/webhooks/{webhook_id}:rotate-secret:
    post:
      tags:
      - webhooks
      summary: A new secret; the old one stays valid (both signatures are sent) for a grace period
      operationId: rotate_webhook_secret_v1_webhooks__webhook_id__rotate_secret_post
      parameters:
      - name: webhook_id
        in: path
        required: true
        schema:
          type: string
          title: Webhook Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Webhook'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}/deliveries:
    get:
      tags:
      - webhooks
      - jobs
      summary: The webhook deliveries of a job, with every attempt
      operationId: job_deliveries_v1_jobs__job_id__deliveries_get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/DeliveryList'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}/viewer:
    get:
      tags:
      - viewer
      summary: 'A browser page showing the job''s GLB, skeleton and animation (auth: ?token= from links.viewer)'
      operationId: job_viewer_v1_jobs__job_id__viewer_get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Token
      responses:
        '200':
          description: Successful Response
          content:
            text/html:
              schema:
                type: string
        default:
          content:
            application/problem+json: {}
            text/html:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
        '303':
          description: Redirect to a tokened URL
  /v1/jobs/{job_id}/viewer/files/{name}:
    get:
      tags:
      - viewer
      summary: 'A file the viewer page loads: an output, or `input-video` (auth: ?token=)'
      operationId: job_viewer_file_v1_jobs__job_id__viewer_files__name__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      - name: token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Token
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/octet-stream: {}
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /healthz:
    get:
      tags:
      - health
      summary: The process is up
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /readyz:
    get:
      tags:
      - health
      summary: Database, broker and blob store reachable
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Service Unavailable
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
components:
  schemas:
    Delivery:
      properties:
        id:
          type: string
          title: Id
          description: the webhook-id header
        endpoint_id:
          type: string
          title: Endpoint Id
        event:
          type: string
          title: Event
        status:
          type: string
          enum:
          - pending
          - succeeded
          - failed
          - refused
          title: Status
        attempts:
          type: integer
          title: Attempts
        next_attempt_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Next Attempt At
        last_status_code:
          anyOf:
          - type: integer
          - type: 'null'
          title: Last Status Code
        last_error:
          anyOf:
          - type: string
          - type: 'null'
          title: Last Error
        log:
          items:
            $ref: '#/components/schemas/DeliveryAttempt'
          type: array
          title: Log
        created_at:
          type: string
          format: date-time
          title: Created At
      type: object
      required:
      - id
      - endpoint_id
      - event
      - status
      - attempts
      - log
      - created_at
      title: Delivery
    DeliveryAttempt:
      properties:
        attempt:
          type: integer
          title: Attempt
        at:
          type: string
          title: At
        status_code:
          anyOf:
          - type: integer
          - type: 'null'
          title: Status Code
        error:
          anyOf:
          - type: string
          - type: 'null'
          title: Error
        duration_ms:
          type: integer
          title: Duration Ms
      type: object
      required:
      - attempt
      - at
      - duration_ms
      title: DeliveryAttempt
    DeliveryList:
      properties:
        deliveries:
          items:
            $ref: '#/components/schemas/Delivery'
          type: array
          title: Deliveries
      type: object
      required:
      - deliveries
      title: DeliveryList
    Health:
      properties:
        status:
          type: string
          enum:
          - ok
          - unavailable
          title: Status
        checks:
          additionalProperties:
            type: string
          type: object
          title: Checks
      type: object
      required:
      - status
      title: Health
    Job:
      properties:
        id:
          type: string
          title: Id
        type:
          type: string
          enum:
          - rig
          - animate
          - pipeline
          - render
          title: Type
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - cancelled
          title: Status
        stage:
          anyOf:
          - type: string
          - type: 'null'
          title: Stage
        progress:
          type: integer
          maximum: 100.0
          minimum: 0.0
          title: Progress
        queue_position:
          anyOf:
          - type: integer
          - type: 'null'
          title: Queue Position
        eta_seconds:
          anyOf:
          - type: integer
          - type: 'null'
          title: Eta Seconds
        attempts:
          type: integer
          title: Attempts
        inputs:
          additionalProperties: true
          type: object
          title: Inputs
        options:
          additionalProperties: true
          type: object
          title: Options
        outputs:
          items:
            $ref: '#/components/schemas/Output'
          type: array
          title: Outputs
        error:
          anyOf:
          - $ref: '#/components/schemas/JobError'
          - type: 'null'
        created_at:
          type: string
          format: date-time
          title: Created At
        started_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Started At
        finished_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Finished At
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
        links:
          additionalProperties:
            type: string
          type: object
          title: Links
      type: object
      required:
      - id
      - type
      - status
      - stage
      - progress
      - queue_position
      - eta_seconds
      - attempts
      - inputs
      - options
      - outputs
      - error
      - created_at
      - started_at
      - finished_at
      - expires_at
      - links
      title: Job
    JobCreate:
      properties:
        type:
          type: string
          enum:
          - rig
          - animate
          - pipeline
          - render
          title: Type
        inputs:
          $ref: '#/components/schemas/JobInputs'
        options:
          additionalProperties: true
          type: object
          title: Options
          description: 'per type: RigOptions, AnimateOptions, PipelineOptions or RenderOptions'
      additionalProperties: false
      type: object
      required:
      - type
      - inputs
      title: JobCreate
    JobError:
      properties:
        code:
          type: string
          title: Code
        message:
          type: string
          title: Message
      type: object
      required:
      - code
      - message
      title: JobError
    JobInputs:
      properties:
        mesh:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Mesh
          description: upload id of a mesh (rig, pipeline, render)
        rig:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Rig
          description: upload id of a rigged GLB, or the id of a succeeded rig job (animate)
        video:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Video
          description: upload id of a video (animate, pipeline)
      additionalProperties: false
      type: object
      title: JobInputs
    JobList:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/Job'
          type: array
          title: Jobs
        next_page_token:
          anyOf:
          - type: string
          - type: 'null'
          title: Next Page Token
      type: object
      required:
      - jobs
      - next_page_token
      title: JobList
    Output:
      properties:
        name:
          type: string
          title: Name
        kind:
          type: string
          title: Kind
        media_type:
          type: string
          title: Media Type
        bytes:
          type: integer
          title: Bytes
        sha256:
          type: string
          title: Sha256
        url:
          type: string
          title: Url
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
        method:
          anyOf:
          - type: string
            enum:
            - model
            - geometric
            - official
          - type: 'null'
          title: Method
          description: 'Rig outputs: the method that made them (what ''auto'' chose); null for other outputs'
        checkpoint:
          anyOf:
          - type: string
          - type: 'null'
          title: Checkpoint
          description: 'With method ''model'' or ''official'': the checkpoint used (e.g. ''skin-v1'')'
      type: object
      required:
      - name
      - kind
      - media_type
      - bytes
      - sha256
      - url
      title: Output
    PresignRequest:
      properties:
        filename:
          anyOf:
          - type: string
            maxLength: 255
          - type: 'null'
          title: Filename
      additionalProperties: false
      type: object
      title: PresignRequest
    PresignedUpload:
      properties:
        id:
          type: string
          title: Id
        url:
          type: string
          title: Url
        fields:
          additionalProperties:
            type: string
          type: object
          title: Fields
        max_bytes:
          type: integer
          title: Max Bytes
        expires_at:
          type: string
          format: date-time
          title: Expires At
        complete_url:
          type: string
          title: Complete Url
      type: object
      required:
      - id
      - url
      - fields
      - max_bytes
      - expires_at
      - complete_url
      title: PresignedUpload
    Problem:
      properties:
        type:
          type: string
          title: Type
        title:
          type: string
          title: Title
        status:
          type: integer
          title: Status
        code:
          type: string
          title: Code
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
        instance:
          anyOf:
          - type: string
          - type: 'null'
          title: Instance
      type: object
      required:
      - type
      - title
      - status
      - code
      title: Problem
      description: RFC 9457 problem details (media type application/problem+json).
    Upload:
      properties:
        id:
          type: string
          title: Id
        kind:
          type: string
          enum:
          - mesh
          - rig
          - video
          title: Kind
        format:
          type: string
          title: Format
        media_type:
          type: string
          title: Media Type
        filename:
          anyOf:
          - type: string
          - type: 'null'
          title: Filename
        bytes:
          type: integer
          title: Bytes
        sha256:
          type: string
          title: Sha256
        metadata:
          additionalProperties: true
          type: object
          title: Metadata
        created_at:
          type: string
          format: date-time
          title: Created At
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
      type: object
      required:
      - id
      - kind
      - format
      - media_type
      - filename
      - bytes
      - sha256
      - metadata
      - created_at
      - expires_at
      title: Upload
    Webhook:
      properties:
        id:
          type: string
          title: Id
        url:
          type: string
          title: Url
        events:
          items:
            type: string
          type: array
          title: Events
        description:
          anyOf:
          - type: string
          - type: 'null'
          title: Description
        created_at:
          type: string
          format: date-time
          title: Created At
        disabled_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Disabled At
        disabled_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Disabled Reason
        previous_secret_expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Previous Secret Expires At
        secret:
          anyOf:
          - type: string
          - type: 'null'
          title: Secret
          description: 'whsec_...: returned only on creation and rotation'
      type: object
      required:
      - id
      - url
      - events
      - created_at
      title: Webhook
    WebhookCreate:
      properties:
        url:
          type: string
          maxLength: 2048
          title: Url
          description: http(s) URL that receives POSTs
        events:
          items:
            type: string
            enum:
            - job.succeeded
            - job.failed
            - job.cancelled
          type: array
          minItems: 1
          title: Events
        description:
          anyOf:
          - type: string
            maxLength: 500
          - type: 'null'
          title: Description
      additionalProperties: false
      type: object
      required:
      - url
      title: WebhookCreate
    WebhookList:
      properties:
        webhooks:
          items:
            $ref: '#/components/schemas/Webhook'
          type: array
          title: Webhooks
      type: object
      required:
      - webhooks
      title: WebhookList
