"""The limits a tenant has: their one list (no imports, so that the CLI's parser can read it).

Each is a column of :class:`service.db.TenantQuota` (a tenant's own value, set with ``qshape
tenants quota``) and a setting of :class:`service.settings.Settings` (every other tenant's value);
:mod:`service.quotas` enforces them.
"""

__all__ = ["TENANT_LIMITS"]

#: limit -> (the setting that is its value for every tenant, what it bounds)
TENANT_LIMITS = {
    "active_jobs": ("max_active_jobs", "jobs queued or running at once (429 beyond)"),
    "running_jobs": ("tenant_running_jobs", "jobs the workers run at once; the others wait their turn"),
    "datasets": ("tenant_datasets", "datasets stored (413 beyond)"),
    "stored_bytes": ("tenant_stored_bytes", "bytes of uploads stored (413 beyond)"),
    "uploads_per_minute": ("tenant_uploads_per_minute", "datasets created in a minute (429 beyond)"),
}
