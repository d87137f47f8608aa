"""The API's routers: identify, catalogue (trees, surfaces, images), bulk enrollments, health."""
