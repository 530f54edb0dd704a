"""/docs and /redoc load every asset from the service itself (no CDN: they work without internet).

The rendering itself is checked in a real browser with no DNS in tests/service/test_browser.py.
"""
import re



def test_docs_pages_reference_only_local_assets(client):
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200
        assert not re.search(r"(src|href)=[\"']?(https?:)?//", r.text), r.text
        assets = re.findall(r"(?:src|href)=[\"']([^\"']+)[\"']", r.text)
        assert assets
        for url in assets:
            got = client.get(url)
            assert got.status_code == 200 and len(got.content) > 1000, url
