// GPU readback of clients/three/quaternion-basis.js, for tests/test_browser_decoder.py.
//
// Loads ?glb=URL with GLTFLoader (+ MeshoptDecoder), decodes it with QuaternionBasis, and for each
// frame draws one point per vertex into a 32-bit float render target: vertex v's pixel is
// (v % W, floor(v / W)) and its colour is the world-space position that the module's own patch of
// a material (qb.patch, the same vertex code the mesh renders with) computes on the GPU, times
// the mesh's world matrix (the mesh node's dequantization and the root's centroid c_t).  Sets
// window.qshapeResult to a promise of {gpu, n, K, frameCount, frames: [[x, y, z, ...] per frame],
// mid, zero, zeroFrame, rendered, visibleChanges, ...}; errors reject it.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';
import { QuaternionBasis } from '../../clients/three/quaternion-basis.js';

const VERTEX = /* glsl */ `
uniform vec2 readbackSize;
flat varying vec3 vWorld;
void main() {
	#include <begin_vertex>
	vWorld = ( modelMatrix * vec4( transformed, 1.0 ) ).xyz;
	int w = int( readbackSize.x );
	vec2 pixel = vec2( float( gl_VertexID % w ), float( gl_VertexID / w ) ) + 0.5;
	gl_Position = vec4( pixel / readbackSize * 2.0 - 1.0, 0.0, 1.0 );
	gl_PointSize = 1.0;
}`;
const FRAGMENT = /* glsl */ `
flat varying vec3 vWorld;
void main() { gl_FragColor = vec4( vWorld, 1.0 ); }`;

async function run() {
	const params = new URLSearchParams( location.search );
	const renderer = new THREE.WebGLRenderer( { antialias: false } );
	renderer.setSize( 256, 256 );
	document.body.appendChild( renderer.domElement );
	const gl = renderer.getContext();
	const debug = gl.getExtension( 'WEBGL_debug_renderer_info' );
	const gpu = {
		webgl2: typeof WebGL2RenderingContext !== 'undefined' && gl instanceof WebGL2RenderingContext,
		colorBufferFloat: gl.getExtension( 'EXT_color_buffer_float' ) !== null,
		renderer: gl.getParameter( debug ? debug.UNMASKED_RENDERER_WEBGL : gl.RENDERER ),
	};
	if ( ! gpu.webgl2 || ! gpu.colorBufferFloat ) throw new Error( `no WebGL2 with EXT_color_buffer_float: ${ JSON.stringify( gpu ) }` );

	const loader = new GLTFLoader().setMeshoptDecoder( MeshoptDecoder );
	const gltf = await loader.loadAsync( params.get( 'glb' ) );
	const started = performance.now();
	const qb = await QuaternionBasis.fromGLTF( gltf );
	const { n, mesh } = qb;

	// the readback: a point per vertex, the mesh's own position attribute, no index
	const W = Math.min( n, 4096 ), H = Math.ceil( n / W );
	const target = new THREE.WebGLRenderTarget( W, H, {
		type: THREE.FloatType, format: THREE.RGBAFormat, minFilter: THREE.NearestFilter,
		magFilter: THREE.NearestFilter, depthBuffer: false, generateMipmaps: false,
	} );
	const geometry = new THREE.BufferGeometry();
	geometry.setAttribute( 'position', mesh.geometry.attributes.position );
	const material = qb.patch( new THREE.ShaderMaterial( {
		vertexShader: VERTEX, fragmentShader: FRAGMENT, blending: THREE.NoBlending,
		depthTest: false, depthWrite: false, uniforms: { readbackSize: { value: new THREE.Vector2( W, H ) } },
	} ) );
	const points = new THREE.Points( geometry, material );
	points.frustumCulled = false;
	points.matrixAutoUpdate = false;
	const readScene = new THREE.Scene().add( points );
	const readCamera = new THREE.Camera();
	const pixels = new Float32Array( W * H * 4 );

	function readback() {
		gltf.scene.updateMatrixWorld( true );
		points.matrix.copy( mesh.matrixWorld );
		points.matrixWorldNeedsUpdate = true;
		renderer.setRenderTarget( target );
		renderer.setClearColor( 0x000000, 0 );
		renderer.clear();
		renderer.render( readScene, readCamera );
		renderer.readRenderTargetPixels( target, 0, 0, W, H, pixels );
		renderer.setRenderTarget( null );
		const out = new Array( 3 * n );
		for ( let v = 0; v < n; v ++ ) {
			if ( pixels[ 4 * v + 3 ] !== 1 ) throw new Error( `vertex ${ v } was not drawn` );
			out[ 3 * v ] = pixels[ 4 * v ]; out[ 3 * v + 1 ] = pixels[ 4 * v + 1 ]; out[ 3 * v + 2 ] = pixels[ 4 * v + 2 ];
		}
		return out;
	}

	// the visible path: the patched glTF material rendered to the canvas (it must compile and draw)
	const scene = new THREE.Scene().add( gltf.scene );
	// glTF's default material is fully metallic (black without an environment): make it glow
	for ( const m of [ mesh.material ].flat() ) if ( m.emissive ) m.emissive.setScalar( 0.5 );
	const box = new THREE.Box3().setFromObject( gltf.scene );
	const camera = new THREE.PerspectiveCamera( 45, 1, 0.01, 1000 );
	const centre = box.getCenter( new THREE.Vector3() ), radius = box.getSize( new THREE.Vector3() ).length();
	camera.position.copy( centre ).add( new THREE.Vector3( 0, 0, 2 * radius + 1e-3 ) );
	camera.lookAt( centre );
	const image = new Uint8Array( 4 * 256 * 256 );
	function draw() {
		renderer.setClearColor( 0x000000, 1 );
		renderer.render( scene, camera );
		gl.readPixels( 0, 0, 256, 256, gl.RGBA, gl.UNSIGNED_BYTE, image );
		let lit = 0;
		for ( let i = 0; i < image.length; i += 4 ) if ( image[ i ] || image[ i + 1 ] || image[ i + 2 ] ) lit ++;
		return lit;
	}
	const frames = [];
	let rendered = Infinity;
	const wanted = params.has( 'frames' ) ? params.get( 'frames' ).split( ',' ).map( Number ) : [ ...Array( qb.frameCount ).keys() ];
	for ( const t of wanted ) {
		qb.setFrame( t );
		frames.push( readback() );
		rendered = Math.min( rendered, draw() );
	}
	// setTime halfway between keyframes 0 and 1
	let mid = null;
	if ( qb.frameCount > 1 ) {
		qb.setTime( 0.5 * ( qb.times[ 0 ] + qb.times[ 1 ] ) );
		mid = readback();
	}
	// setWeights(0) at the frame of the largest weights: the base shape, moved by that frame's c_t
	const K4 = 4 * qb.componentCount;
	const norm = ( t ) => qb.frameWeights.subarray( t * K4, ( t + 1 ) * K4 ).reduce( ( a, x ) => a + x * x, 0 );
	let zeroFrame = 0;
	for ( let t = 1; t < qb.frameCount; t ++ ) if ( norm( t ) > norm( zeroFrame ) ) zeroFrame = t;
	qb.setFrame( zeroFrame );
	draw();
	const moved = image.slice();
	qb.setWeights( new Float32Array( K4 ) );
	const zero = readback();
	draw();
	// the visible mesh changes with the weights alone (same node transforms): its material is patched
	const visibleChanges = image.some( ( value, i ) => value !== moved[ i ] );
	return {
		gpu, n, K: qb.componentCount, frameCount: qb.frameCount, times: Array.from( qb.times ),
		textureSize: [ qb.texture.image.width, qb.texture.image.height ], frameIndices: wanted,
		frames, mid, zero, zeroFrame, rendered, visibleChanges, seconds: ( performance.now() - started ) / 1000,
		programs: renderer.info.programs.length,
	};
}

window.qshapeResult = run();
