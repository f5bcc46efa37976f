// /redoc: ReDoc on the API's OpenAPI document.  Loaded before ReDoc's bundle, with the page's nonce.
"use strict";
(() => {
  // ReDoc styles itself with <style> elements its script makes, some of them as the bundle
  // loads, before it reads any option; the page's CSP lets only elements with this nonce
  // apply.  Elements the script makes get it here; <style> in injected markup does not.
  const nonce = document.currentScript.nonce;
  const createElement = document.createElement.bind(document);
  document.createElement = (tag, options) => {
    const node = createElement(tag, options);
    if (String(tag).toLowerCase() === "style") node.nonce = nonce;
    return node;
  };
  window.addEventListener("DOMContentLoaded", () => {
    document.body.style.margin = "0";  // CSSOM, which the CSP allows: ReDoc fills the window
    const container = document.getElementById("redoc");
    Redoc.init(container.dataset.openapiUrl, {}, container);
  });
})();
